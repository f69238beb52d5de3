"""Smooth 6-DoF flights inside a scene, and the sensor rig (camera / LiDAR extrinsics).

World frame W: x, y on the floor, z up, the room centred at the origin. The flight is an orbit
around the room's middle at about ``speed`` m/s, with smooth radial, vertical and angular
wobbles, and the camera looks at a target that wanders near the middle, so it always sees the
objects there with the walls behind them (occlusion), and the LiDAR's x axis points where the
camera looks. Poses are analytic in t, so a pose exists at any render time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evloc_jax.data.synthetic.scene import Scene, inside_free_space

# LiDAR frame L: x forward, y left, z up; mounted 10 cm above and 3 cm behind the left camera, with
# a small fixed tilt so that no axis is exactly shared (a real extrinsic is never clean).
_R_C_L_AXES = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # columns: L axes in C


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def lidar_to_camera() -> np.ndarray:
    """T_C_L (4, 4): maps LiDAR-frame points into the left event camera frame."""
    T = np.eye(4)
    T[:3, :3] = _rot_x(np.deg2rad(1.5)) @ _R_C_L_AXES  # LiDAR pitched 1.5 deg relative to camera
    T[:3, 3] = [0.0, -0.10, -0.03]  # LiDAR origin in camera coords: 10 cm up (y down), 3 cm behind
    return T


def right_to_left(baseline: float) -> np.ndarray:
    """T_Cl_Cr (4, 4): maps right-camera points into the left camera (right camera at +x)."""
    T = np.eye(4)
    T[0, 3] = baseline
    return T


@dataclass(frozen=True)
class Flight:
    """An analytic flight; ``camera_poses(t)`` gives T_W_C (len(t), 4, 4) of the left camera."""

    center: np.ndarray  # (2,) orbit centre (x, y)
    radius: float
    omega: float  # orbit angular speed rad/s
    theta0: float
    height: float  # mean camera z
    wob: np.ndarray  # (8, 3) amplitude, frequency Hz, phase of the wobbles
    target_z: float

    def positions(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, np.float64)
        w = lambda k: self.wob[k, 0] * np.sin(2 * np.pi * self.wob[k, 1] * t + self.wob[k, 2])
        r = self.radius + w(0)
        th = self.theta0 + self.omega * t
        return np.stack([self.center[0] + r * np.cos(th), self.center[1] + r * np.sin(th),
                         self.height + w(1)], axis=-1)

    def camera_poses(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, np.float64))
        w = lambda k: self.wob[k, 0] * np.sin(2 * np.pi * self.wob[k, 1] * t + self.wob[k, 2])
        p = self.positions(t)
        target = np.stack([self.center[0] + w(2), self.center[1] + w(3), self.target_z + w(4)], -1)
        fwd = target - p
        fwd /= np.linalg.norm(fwd, axis=-1, keepdims=True)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right, axis=-1, keepdims=True)
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd], axis=-1)  # columns: camera axes in W
        # extra yaw / pitch / roll wobble about the camera's own axes
        R = R @ _euler_zyx(w(5), w(6), w(7))
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = R
        T[:, :3, 3] = p
        return T


def _euler_zyx(rx: np.ndarray, ry: np.ndarray, rz: np.ndarray) -> np.ndarray:
    """(N, 3, 3) = Rz @ Ry @ Rx for angle arrays (N,)."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    o, z = np.ones_like(rx), np.zeros_like(rx)
    Rx = np.stack([o, z, z, z, cx, -sx, z, sx, cx], -1).reshape(-1, 3, 3)
    Ry = np.stack([cy, z, sy, z, o, z, -sy, z, cy], -1).reshape(-1, 3, 3)
    Rz = np.stack([cz, -sz, z, sz, cz, z, z, z, o], -1).reshape(-1, 3, 3)
    return Rz @ Ry @ Rx


def default_orbit_radius(scene: Scene) -> float:
    return 0.6 * float(min(scene.room_half[0], scene.room_half[1]))


def make_flight(seed: int, scene: Scene, *, speed: float, orbit_radius: float | None,
                wobble_deg: float) -> Flight:
    """A random smooth flight (see the module docstring); speed in m/s, wobble in degrees."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xF1167]))
    radius = default_orbit_radius(scene) if orbit_radius is None else float(orbit_radius)
    floor = -scene.room_half[2]
    wa = np.deg2rad(wobble_deg)
    wob = np.array([
        [0.25, rng.uniform(0.05, 0.15), rng.uniform(0, 2 * np.pi)],  # radial, m
        [0.25, rng.uniform(0.05, 0.2), rng.uniform(0, 2 * np.pi)],  # height, m
        [0.6, rng.uniform(0.03, 0.1), rng.uniform(0, 2 * np.pi)],  # target x, m
        [0.6, rng.uniform(0.03, 0.1), rng.uniform(0, 2 * np.pi)],  # target y, m
        [0.3, rng.uniform(0.03, 0.1), rng.uniform(0, 2 * np.pi)],  # target z, m
        [wa, rng.uniform(0.1, 0.3), rng.uniform(0, 2 * np.pi)],  # pitch about camera x
        [wa, rng.uniform(0.1, 0.3), rng.uniform(0, 2 * np.pi)],  # yaw about camera y
        [wa, rng.uniform(0.1, 0.3), rng.uniform(0, 2 * np.pi)],  # roll about camera z
    ])
    wob[:, 1] *= max(speed, 0.05)  # wobbles quicken with the flight, vanish when hovering
    wob[:2, 0] *= min(speed, 1.0)
    if speed == 0:
        wob[:, 0] = 0.0
    return Flight(center=np.zeros(2), radius=radius, omega=speed / radius,
                  theta0=rng.uniform(0, 2 * np.pi), height=floor + 1.3, wob=wob, target_z=floor + 0.9)


def check_flight(flight: Flight, scene: Scene, duration: float, extra_offsets: list[np.ndarray],
                 margin: float = 0.3) -> None:
    """Raise ValueError if any camera (left, or left @ offset) comes within ``margin`` m of a wall
    or an object during [0, duration] s (sampled at 100 Hz)."""
    t = np.linspace(0.0, duration, max(2, int(duration * 100) + 1))
    T = flight.camera_poses(t)
    for off in [np.eye(4)] + list(extra_offsets):
        pos = (T @ off)[:, :3, 3]
        ok = inside_free_space(scene, pos, margin)
        if not ok.all():
            k = int(np.argmin(ok))
            raise ValueError(
                f"the trajectory leaves the free space of the room at t = {t[k]:.2f} s (camera at "
                f"{np.round(pos[k], 2).tolist()} m, room half-size {np.round(scene.room_half, 2).tolist()} m); "
                f"use a smaller orbit_radius (now {flight.radius:.2f} m) or a bigger room")
