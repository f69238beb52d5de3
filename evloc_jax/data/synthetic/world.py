"""The world of a sequence: its scene, flight and sensor rig, the labelled poses and the map.

Frames (see docs/synthetic.md): world W (scene), left camera C (x right, y down, z forward),
LiDAR L (x forward, y left, z up) with T_C_L = ``trajectory.lidar_to_camera()``, map frame L0 =
the LiDAR frame at t = 0, so that camera-frame points at pose i are
``T_C_L @ Ln_T_L0[i] @ X_L0``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from evloc_jax.data.synthetic.config import SimulationConfig
from evloc_jax.data.synthetic.lidar import sample_map
from evloc_jax.data.synthetic.scene import Scene, make_scene
from evloc_jax.data.synthetic.trajectory import (
    Flight,
    _euler_zyx,
    check_flight,
    default_orbit_radius,
    lidar_to_camera,
    make_flight,
    right_to_left,
)


class World(NamedTuple):
    """Everything a sequence is simulated from (also handy for tests and previews)."""

    scene: Scene
    flight: Flight
    T_C_L: np.ndarray  # (4, 4) LiDAR -> left camera
    T_Cl_Cr: np.ndarray  # (4, 4) right camera -> left camera


def build_world(config: SimulationConfig, seed: int) -> World:
    """Scene, flight and rig of a sequence; raises ValueError if the flight leaves the room."""
    probe = make_scene(seed, config.room_size, n_objects=0, n_panels=0)  # same room draw as below
    radius = default_orbit_radius(probe) if config.orbit_radius is None else config.orbit_radius
    keep_out = max(0.2, radius - 1.3)  # objects stay >= ~1 m from the orbit (wobble 0.25 m)
    scene = make_scene(seed, config.room_size, n_objects=config.n_objects, n_panels=config.n_panels,
                       keep_out_radius=keep_out, texture_contrast=config.texture_contrast)
    flight = make_flight(seed, scene, speed=config.speed, orbit_radius=radius, wobble_deg=config.wobble_deg)
    T_Cl_Cr = right_to_left(config.baseline)
    check_flight(flight, scene, config.duration, [T_Cl_Cr] if config.right_camera else [])
    return World(scene, flight, lidar_to_camera(), T_Cl_Cr)


def label_offsets(n: int, rng: np.random.Generator, max_deg: float, max_m: float) -> np.ndarray:
    """(n, 4, 4) offsets D_i (D_0 = I) with angles uniform in +-max_deg, shifts in +-max_m."""
    ang = np.deg2rad(rng.uniform(-max_deg, max_deg, (n, 3)))
    D = np.tile(np.eye(4), (n, 1, 1))
    D[:, :3, :3] = _euler_zyx(ang[:, 0], ang[:, 1], ang[:, 2])
    D[:, :3, 3] = rng.uniform(-max_m, max_m, (n, 3))
    D[0] = np.eye(4)
    return D


def pose_labels(world: World, ts_us: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ln_T_L0 and Cn_T_C0 (N, 4, 4) of the labelled poses ``T_C_W_label[i] = D_i @ T_C_W[i]``."""
    T_W_C = world.flight.camera_poses(ts_us * 1e-6)
    T_C_W_lab = offsets @ np.linalg.inv(T_W_C)
    Cn_T_C0 = T_C_W_lab @ T_W_C[0]
    T_L_C = np.linalg.inv(world.T_C_L)
    Ln_T_L0 = T_L_C @ Cn_T_C0 @ world.T_C_L
    return Ln_T_L0, Cn_T_C0


def map_points(world: World, config: SimulationConfig, rng: np.random.Generator) -> np.ndarray:
    """The LiDAR map (N, 3) float64 in the map frame L0 (``lidar.sample_map`` of the scene)."""
    pts_W = sample_map(world.scene, rng, spacing=config.map_spacing, noise=config.map_noise,
                       holes=config.map_holes, outliers=config.map_outliers)
    T_W_L0 = world.flight.camera_poses(np.zeros(1))[0] @ world.T_C_L
    return (pts_W - T_W_L0[:3, 3]) @ T_W_L0[:3, :3]
