"""Procedural scenes: a room of oriented boxes with textured faces, built from a seed.

A scene is a set of boxes in the world frame W (x, y on the floor, z up, metres). Box 0 is the
room, seen from inside (rays hit its far side); the others are solid objects standing in the
middle (so they occlude the walls behind them) and thin panels (posters, boards) hung on walls.
Every face carries a texture from a small family (stripes, checkers, noise blobs, posters) with a
random scale, so edges appear at several image scales. Everything is plain numpy arrays so the
ray caster (``render.py``) can be jitted over them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# texture types
STRIPES, CHECKERS, BLOBS, POSTERS = 0, 1, 2, 3
N_WAVES = 3  # sinusoids summed by the blob texture
N_RECTS = 4  # rectangles of the poster texture
# params per face: type, a0, a1, scale, angle, phase, waves (N_WAVES x 3), rects (N_RECTS x 5)
N_PARAMS = 6 + 3 * N_WAVES + 5 * N_RECTS


@dataclass(frozen=True)
class Scene:
    """Boxes and textures of one scene (all in the world frame W, metres).

    center: (B, 3) box centres; rotation: (B, 3, 3) R_W_box (box axes as columns);
    half: (B, 3) half extents; inside: (B,) bool, True for the room (seen from inside);
    texture: (B, 6, N_PARAMS) float, one texture per face (-x, +x, -y, +y, -z, +z);
    room_half: (3,) half extents of the room (centred at the origin, floor at z = -room_half[2]).
    """

    center: np.ndarray
    rotation: np.ndarray
    half: np.ndarray
    inside: np.ndarray
    texture: np.ndarray
    room_half: np.ndarray

    @property
    def n_boxes(self) -> int:
        return int(self.center.shape[0])

    def face_areas(self) -> np.ndarray:
        """(B, 6) area of each face in m^2 (for sampling the LiDAR map)."""
        h = self.half
        ayz, axz, axy = 4 * h[:, 1] * h[:, 2], 4 * h[:, 0] * h[:, 2], 4 * h[:, 0] * h[:, 1]
        return np.stack([ayz, ayz, axz, axz, axy, axy], axis=1)


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _texture(rng: np.random.Generator, kind: int | None = None, contrast: float = 1.0) -> np.ndarray:
    """Random texture parameters for one face (see ``render.texture_albedo``); ``contrast`` in
    [0, 1] scales the albedo differences within the face (0: a plain face)."""
    p = np.zeros(N_PARAMS)
    p[0] = rng.integers(0, 4) if kind is None else kind
    a0, a1 = rng.uniform(0.2, 0.45), rng.uniform(0.6, 0.95)
    if rng.random() < 0.5:
        a0, a1 = a1, a0
    p[1], p[2] = a0, a1
    p[3] = np.exp(rng.uniform(np.log(0.15), np.log(1.0)))  # period / cell size in metres
    p[4] = rng.uniform(0, np.pi)
    p[5] = rng.uniform(0, 2 * np.pi)
    freq, th = rng.uniform(0.8, 4.0, N_WAVES), rng.uniform(0, np.pi, N_WAVES)  # cycles per metre
    waves = np.stack([freq * np.cos(th), freq * np.sin(th), rng.uniform(0, 2 * np.pi, N_WAVES)], 1)
    p[6 : 6 + 3 * N_WAVES] = waves.ravel()
    rects = np.stack(
        [
            rng.uniform(-1.5, 1.5, N_RECTS),
            rng.uniform(-1.0, 1.0, N_RECTS),
            rng.uniform(0.15, 0.6, N_RECTS),
            rng.uniform(0.15, 0.5, N_RECTS),
            rng.uniform(0.1, 0.95, N_RECTS),
        ],
        axis=1,
    )
    rects[:, 4] = a0 + contrast * (rects[:, 4] - a0)
    p[6 + 3 * N_WAVES :] = rects.ravel()
    p[2] = a0 + contrast * (a1 - a0)
    return p


def make_scene(seed: int, room_size: tuple[float, float, float] | None = None,
               n_objects: int = 5, n_panels: int = 4, keep_out_radius: float = 1.2,
               texture_contrast: float = 1.0) -> Scene:
    """Build a random room from ``seed``.

    room_size: (length x, width y, height z) in metres, or None for a random 7-10 x 6-8 x 2.8-3.4 m
    room. n_objects solid boxes (0.3-1.2 m) stand wholly inside a disk of radius
    ``keep_out_radius`` around the room centre (the camera flies outside it); n_panels thin boards
    hang on the walls. texture_contrast in [0, 1] scales the albedo contrast within each face (0:
    plain faces, edges only where faces meet or occlude).
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5CE7E]))
    if room_size is None:
        room_size = (rng.uniform(7.0, 10.0), rng.uniform(6.0, 8.0), rng.uniform(2.8, 3.4))
    room_half = np.asarray(room_size, dtype=np.float64) / 2
    centers, rots, halves, inside, tex = [], [], [], [], []

    def add(c, R, h, ins, faces):
        centers.append(np.asarray(c, float))
        rots.append(R)
        halves.append(np.asarray(h, float))
        inside.append(ins)
        tex.append(np.stack(faces))

    # the room: walls get any texture, the floor checkers or blobs, the ceiling plain-ish stripes
    wall_faces = [_texture(rng, contrast=texture_contrast) for _ in range(4)]
    add(np.zeros(3), np.eye(3), room_half, True,
        wall_faces + [_texture(rng, rng.choice([CHECKERS, BLOBS]), texture_contrast),
                      _texture(rng, STRIPES, texture_contrast)])
    floor_z = -room_half[2]
    for _ in range(n_objects):
        h = rng.uniform(0.15, 0.6, 3)
        h[2] = rng.uniform(0.25, 0.9)
        r_max = max(0.0, keep_out_radius - float(np.hypot(h[0], h[1])))  # whole box inside the disk
        r, a = r_max * np.sqrt(rng.uniform(0.0, 1.0)), rng.uniform(0, 2 * np.pi)
        c = np.array([r * np.cos(a), r * np.sin(a), floor_z + h[2] + rng.uniform(0.0, 0.4)])
        add(c, _yaw(rng.uniform(0, np.pi)), h, False, [_texture(rng, contrast=texture_contrast) for _ in range(6)])
    for k in range(n_panels):
        wall = k % 4  # 0: -x wall, 1: +x, 2: -y, 3: +y
        axis, sign = (0, -1.0) if wall == 0 else (0, 1.0) if wall == 1 else (1, -1.0) if wall == 2 else (1, 1.0)
        other = 1 - axis
        h = np.zeros(3)
        h[axis] = 0.02
        h[other] = rng.uniform(0.3, 0.9)
        h[2] = rng.uniform(0.25, 0.6)
        c = np.zeros(3)
        c[axis] = sign * (room_half[axis] - 0.03)
        c[other] = rng.uniform(-1, 1) * (room_half[other] - h[other] - 0.2)
        c[2] = rng.uniform(-0.3, 0.6)
        add(c, np.eye(3), h, False, [_texture(rng, POSTERS, texture_contrast) for _ in range(6)])
    return Scene(
        center=np.stack(centers), rotation=np.stack(rots), half=np.stack(halves),
        inside=np.asarray(inside), texture=np.stack(tex), room_half=room_half,
    )


def inside_free_space(scene: Scene, points: np.ndarray, margin: float) -> np.ndarray:
    """(N,) bool: points (N, 3) lie in the room at least ``margin`` metres from walls and objects."""
    points = np.asarray(points, float)
    ok = np.all(np.abs(points) < scene.room_half - margin, axis=-1)
    for b in range(1, scene.n_boxes):
        local = (points - scene.center[b]) @ scene.rotation[b]
        ok &= ~np.all(np.abs(local) < scene.half[b] + margin, axis=-1)
    return ok
