"""ESIM-style event generation from successive log-intensity renders, vectorised over pixels.

Each pixel holds a reference log intensity ``ref`` (set from the first render). Between two
renders (L0 at t0, L1 at t1) the log intensity is taken as linear in time; every crossing of
``ref + k * C+`` (or ``ref - k * C-``) emits one event, timestamped where the line crosses the
level, with polarity 1 (brighter) or 0 (darker), and the reference moves by one threshold. The
thresholds C+ and C- are drawn per pixel (mismatch). An event closer than the refractory period
to the previous emitted event of its pixel is dropped (the reference still moves, so the change it
stood for is lost, as in a real pixel that is blind while it resets). Background-activity noise is
Poisson per pixel; hot pixels fire at a high Poisson rate. Only loops over the crossing count k
(a few per interval), never over pixels or events.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class EventBatch:
    """Events of one render interval, sorted by t: x, y uint16, t int64 us, p int8 (0/1)."""

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    p: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])


class EventCamera:
    """Per-pixel state of one simulated event camera (H, W); see the module docstring.

    contrast: mean threshold C (log units); contrast_sigma: std of the per-pixel thresholds;
    refractory_us: dead time after an event; noise_rate_hz: background activity per pixel;
    hot_pixels / hot_pixel_rate_hz: a few pixels that fire on their own; rng: numpy Generator.
    """

    def __init__(self, height: int, width: int, *, contrast: float, contrast_sigma: float,
                 refractory_us: float, noise_rate_hz: float, hot_pixels: int,
                 hot_pixel_rate_hz: float, rng: np.random.Generator):
        self.height, self.width = height, width
        self.rng = rng
        lo = 0.25 * contrast
        self.c_pos = np.maximum(rng.normal(contrast, contrast_sigma, (height, width)), lo)
        self.c_neg = np.maximum(rng.normal(contrast, contrast_sigma, (height, width)), lo)
        self.c_min = (1.0 - 1e-9) * min(self.c_pos.min(), self.c_neg.min())  # crossings prefilter
        self.refractory = float(refractory_us)
        self.noise_rate = float(noise_rate_hz)
        n_hot = min(int(hot_pixels), height * width)
        self.hot = rng.choice(height * width, size=n_hot, replace=False) if n_hot else np.zeros(0, np.int64)
        self.hot_rate = float(hot_pixel_rate_hz)
        self.ref: np.ndarray | None = None
        self.last_t = np.full((height, width), -np.inf)

    def reset(self, log_image: np.ndarray) -> None:
        """Set the reference log intensity (H, W) from the first render."""
        self.ref = np.asarray(log_image, np.float64).copy()

    def step(self, L0: np.ndarray, L1: np.ndarray, t0_us: float, t1_us: float) -> EventBatch:
        """Events in (t0, t1] for log intensity going linearly from L0 to L1 (both (H, W))."""
        if self.ref is None:
            raise ValueError("EventCamera.step before reset: call reset(first_render) first")
        pix = np.arange(self.height * self.width)
        xs, ys, ts, ps = [], [], [], []
        self.crossings(pix, np.ravel(L0), np.ravel(L1), t0_us, t1_us, xs, ys, ts, ps)
        self.noise(t0_us, t1_us, xs, ys, ts, ps)
        return self.batch(xs, ys, ts, ps, t0_us, t1_us)

    def crossings(self, pix, L0, L1, t0_us, t1_us, xs, ys, ts, ps) -> None:
        """Append the threshold crossings of pixels ``pix`` (n,) flat ids (each at most once)
        whose log intensity goes linearly from L0 to L1 (n,) over (t0, t1] (scalars or (n,) us),
        updating their reference and refractory state; times are float us, unsorted."""
        pix = np.asarray(pix, np.int64)
        L1 = np.asarray(L1, np.float64)
        # Only a pixel whose L1 is at least one threshold from its reference changes any state;
        # |L1 - ref| >= the smallest threshold of the camera is a cheap superset of those.
        cand = np.flatnonzero(np.abs(L1 - self.ref.ravel()[pix]) >= self.c_min)
        if cand.size == 0:
            return
        pix, L1 = pix[cand], L1[cand]
        ref = self.ref.ravel()[pix]
        L0 = np.asarray(L0, np.float64)
        L0 = L0[cand] if L0.ndim else np.broadcast_to(L0, pix.shape)
        sub = lambda a: a[cand] if a.ndim else np.broadcast_to(a, pix.shape)
        t0 = sub(np.asarray(t0_us, np.float64))
        span = sub(np.asarray(t1_us, np.float64)) - t0
        c_pos, c_neg = self.c_pos.ravel()[pix], self.c_neg.ravel()[pix]
        dl = L1 - L0
        n_pos = np.where(L1 > ref, np.floor((L1 - ref) / c_pos), 0).astype(np.int64)
        n_neg = np.where(L1 < ref, np.floor((ref - L1) / c_neg), 0).astype(np.int64)
        for n, c, sign, pol in ((n_pos, c_pos, 1.0, 1), (n_neg, c_neg, -1.0, 0)):
            idx = np.flatnonzero(n)
            if idx.size == 0:
                continue
            n_i, c_i, ref_i = n[idx], c[idx], ref[idx]
            l0_i, dl_i, t0_i, span_i = L0[idx], dl[idx], t0[idx], span[idx]
            safe = np.where(dl_i == 0, 1.0, dl_i)
            last = self.last_t.ravel()[pix[idx]]
            for k in range(1, int(n_i.max()) + 1):  # loop over crossing number, vector over pixels
                m = n_i >= k
                level = ref_i[m] + sign * k * c_i[m]
                frac = np.clip((level - l0_i[m]) / safe[m], 0.0, 1.0)
                t_k = t0_i[m] + frac * span_i[m]
                keep = t_k - last[m] >= self.refractory
                sel = np.flatnonzero(m)[keep]
                last[sel] = t_k[keep]
                p_sel = pix[idx[sel]]
                xs.append(p_sel % self.width)
                ys.append(p_sel // self.width)
                ts.append(t_k[keep])
                ps.append(np.full(sel.size, pol, np.int8))
            self.last_t.ravel()[pix[idx]] = last
        self.ref.ravel()[pix] = ref + n_pos * c_pos - n_neg * c_neg

    @staticmethod
    def batch(xs, ys, ts, ps, t0_us: float, t1_us: float) -> EventBatch:
        """The collected events as one EventBatch sorted by t (rounded to us, kept in (t0, t1])."""
        if not ts:
            z = np.zeros(0)
            return EventBatch(z.astype(np.uint16), z.astype(np.uint16), z.astype(np.int64), z.astype(np.int8))
        t = np.rint(np.concatenate(ts)).astype(np.int64)
        t = np.clip(t, int(np.floor(t0_us)) + 1, int(np.floor(t1_us)))  # stay inside (t0, t1]
        order = np.argsort(t, kind="stable")
        return EventBatch(
            x=np.concatenate(xs).astype(np.uint16)[order], y=np.concatenate(ys).astype(np.uint16)[order],
            t=t[order], p=np.concatenate(ps).astype(np.int8)[order],
        )

    def noise(self, t0_us, t1_us, xs, ys, ts, ps) -> None:
        """Append background-activity and hot-pixel events in (t0, t1] to the lists."""
        dt_s = (t1_us - t0_us) * 1e-6
        n_ba = self.rng.poisson(self.noise_rate * self.height * self.width * dt_s) if self.noise_rate else 0
        n_hot = self.rng.poisson(self.hot_rate * dt_s, self.hot.size) if self.hot.size else np.zeros(0, int)
        pix = np.concatenate([self.rng.integers(0, self.height * self.width, n_ba),
                              np.repeat(self.hot, n_hot)]).astype(np.int64)
        if pix.size == 0:
            return
        xs.append(pix % self.width)
        ys.append(pix // self.width)
        ts.append(t0_us + (1.0 - self.rng.random(pix.size)) * (t1_us - t0_us))  # in (t0, t1]
        ps.append(self.rng.integers(0, 2, pix.size).astype(np.int8))
