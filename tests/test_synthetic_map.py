"""The LiDAR map sampler: density, noise, holes and outliers (plain numpy, no rendering)."""

import numpy as np

from evloc_jax.data.synthetic.lidar import sample_map
from evloc_jax.data.synthetic.scene import make_scene


def _surface_distance(scene, pts):
    """Distance (N,) of points to the nearest box face (plain numpy reference)."""
    best = np.full(len(pts), np.inf)
    for b in range(scene.n_boxes):
        local = (pts - scene.center[b]) @ scene.rotation[b]
        h = scene.half[b]
        outside = np.linalg.norm(np.maximum(np.abs(local) - h, 0), axis=1)
        inside = np.min(h - np.abs(local), axis=1)
        best = np.minimum(best, np.where(outside > 0, outside, np.abs(inside)))
    return best


def test_density_noise_holes_outliers():
    scene = make_scene(3, room_size=(6.0, 5.0, 3.0))
    area = scene.face_areas().sum()
    clean = sample_map(scene, np.random.default_rng(0), spacing=0.1)
    assert 0.6 * area / 0.01 < len(clean) <= 1.05 * area / 0.01  # ~one point per 10 x 10 cm (minus hidden)
    assert _surface_distance(scene, clean).max() < 1e-9
    noisy = sample_map(scene, np.random.default_rng(0), spacing=0.1, noise=0.02)
    d = _surface_distance(scene, noisy)
    assert 0.01 < np.sqrt(np.mean(d**2)) < 0.03
    holed = sample_map(scene, np.random.default_rng(0), spacing=0.1, holes=5)
    assert len(holed) < len(clean) - 5 * 0.5 * np.pi * 0.3**2 / 0.01
    out = sample_map(scene, np.random.default_rng(0), spacing=0.1, outliers=0.1)
    far = _surface_distance(scene, out) > 0.05
    assert abs(far.mean() - 0.1) < 0.02
    assert np.all(np.abs(out) <= scene.room_half + 1e-9)
