"""Named simulator settings shared by the synthetic benchmark, the ablations and ``evloc demo``.

``SMALL_SENSOR``: the camera and flight of the shipped small checkpoint's training data
(``experiments/synthetic_data.py``) and of the demo's held-out sequence, which must match: the
network only knows this focal length, resolution, event density and pose rate.
160 x 128 px (focal 128 px), 20 poses/s (100 ms windows overlapping by half), 0.5 m/s flight, one
sample per pixel, renders at least 1 ms apart with a 3-step refinement threshold (crossings in
between are interpolated linearly; ~10x cheaper than the defaults on textured scenes), no
grayscale frames.
Scenes: plain faces (``texture_contrast`` 0: shading only), so the events come from where faces
meet or occlude, which is what a network that sees only depth can match (the 30 % textures of
the second to sixth sessions add events no depth edge explains: docs/results.md, seventh
session); LiDAR map points every 3.5 cm (``map_spacing``), about 1.5 px apart at 3 m, so the
depth input and the supervised target flow cover ~4x the pixels of the 7 cm default
(docs/results.md).
Focal 256 px (``focal_ratio`` 1.6, ``experiments/synthetic_data.py --focal-ratio``) was tried in the
sixth session: a pixel of flow error costs half the angle, but from scratch the network learned
far slower (docs/results.md), so the shipped camera stays at 128 px.
"""

SMALL_SENSOR = dict(width=160, height=128, supersample=1, pose_rate_hz=20.0, speed=0.5,
                    min_render_dt_us=1000, max_render_dt_us=10_000, max_log_step=3.0, grayscale=False,
                    texture_contrast=0.0, map_spacing=0.035, focal_ratio=0.8)
