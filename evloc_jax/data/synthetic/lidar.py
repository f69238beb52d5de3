"""The LiDAR global map: points on every surface of a scene, with noise, holes and outliers."""

from __future__ import annotations

import numpy as np

from evloc_jax.data.synthetic.scene import Scene

_AXES = np.array([0, 0, 1, 1, 2, 2])
_SIGNS = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0])


def sample_map(scene: Scene, rng: np.random.Generator, *, spacing: float, noise: float = 0.0,
               holes: int = 0, outliers: float = 0.0) -> np.ndarray:
    """Map points (N, 3) float64 in the world frame W.

    Every face gets a jittered grid of about one point per ``spacing`` x ``spacing`` m (stratified:
    one uniform point per cell), then Gaussian noise of std ``noise`` m along the face normal.
    Points hidden inside a solid box (a wall behind a panel) are dropped. ``holes`` discs of
    radius 0.3-0.8 m around random map points are emptied; a fraction ``outliers`` of extra points
    is scattered uniformly in the room.
    """
    pts = []
    for b in range(scene.n_boxes):
        h = scene.half[b]
        for f in range(6):
            a, s = _AXES[f], _SIGNS[f]
            u_ax, v_ax = [i for i in range(3) if i != a]
            nu = max(1, int(round(2 * h[u_ax] / spacing)))
            nv = max(1, int(round(2 * h[v_ax] / spacing)))
            gu, gv = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
            local = np.zeros((nu * nv, 3))
            local[:, u_ax] = -h[u_ax] + (gu.ravel() + rng.random(nu * nv)) * (2 * h[u_ax] / nu)
            local[:, v_ax] = -h[v_ax] + (gv.ravel() + rng.random(nv * nu)) * (2 * h[v_ax] / nv)
            local[:, a] = s * h[a] + noise * rng.standard_normal(nu * nv)
            pts.append(local @ scene.rotation[b].T + scene.center[b])
    pts = np.concatenate(pts)
    hidden = np.zeros(len(pts), bool)
    for b in range(1, scene.n_boxes):
        local = (pts - scene.center[b]) @ scene.rotation[b]
        hidden |= np.all(np.abs(local) < scene.half[b] - 1e-4, axis=1)
    pts = pts[~hidden]
    if holes:
        centres = pts[rng.choice(len(pts), size=holes, replace=False)]
        radii = rng.uniform(0.3, 0.8, holes)
        keep = np.ones(len(pts), bool)
        for c, r in zip(centres, radii):  # loop over a handful of holes, vector over points
            keep &= np.sum((pts - c) ** 2, axis=1) > r * r
        pts = pts[keep]
    if outliers > 0:
        n_out = int(round(outliers * len(pts) / (1 - outliers)))
        extra = rng.uniform(-scene.room_half, scene.room_half, (n_out, 3))
        pts = np.concatenate([pts, extra])
    return pts
