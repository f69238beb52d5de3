"""A lazily read M3ED sequence (layout in method.md §13): events, poses, calibration, local maps.

Files, for sequence ``<seq>`` under ``root``: ``<seq>_data.h5`` (events, calibration, OVC images),
``<seq>_pose_gt.h5`` (poses) and ``<seq>_global.pcd`` (the map, first-LiDAR frame L0). HDF5 files
stay open and only slices are read: an event window reads ``ms_map_idx`` around the window, then
that slice of ``t``, then searchsorted gives the exact ``(t_i - window, t_i]`` bounds.

Frames and directions (see docs/data.md):
- ``Ln_T_L0[i]`` maps map points (L0) into the LiDAR frame at pose i;
- ``/ouster/calib/T_to_prophesee_left`` maps LiDAR points into the left event camera;
- ``/prophesee/right/calib/T_to_prophesee_left`` maps right-camera points into the left camera, so
  a point of the left camera frame is ``inv(T) @ X_left`` in the right camera frame.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from evloc_jax.data import h5util, splits
from evloc_jax.data.pcd import read_pcd
from evloc_jax.data.types import CameraCalib, EventWindow
from evloc_jax.errors import BadDataError
from evloc_jax.events.checks import EventError, check_events, check_index_map, check_sorted

CAMERAS = ("left", "right")


def _as_str(v) -> str:
    v = v[()] if hasattr(v, "shape") and v.shape == () else v
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray):
        v = v.reshape(-1)[0]
        return v.decode() if isinstance(v, bytes) else str(v)
    return str(v)


def local_map_cols(P: np.ndarray, T_lidar_map: np.ndarray, T_cam_lidar: np.ndarray, x_range,
                   y_range) -> np.ndarray:
    """Map points ``P`` (3, N) float32 -> camera-frame points (M, 3) float32 of those inside the
    LiDAR-frame box (x_range, y_range, strict): only x, y are computed for every point, the full
    transform ``T_cam_lidar @ T_lidar_map`` only for the kept ones."""
    T1 = np.asarray(T_lidar_map, np.float64)
    xy = T1[:2, :3].astype(np.float32) @ P + T1[:2, 3:].astype(np.float32)
    keep = ((xy[0] > x_range[0]) & (xy[0] < x_range[1]) & (xy[1] > y_range[0])
            & (xy[1] < y_range[1]))
    T = np.asarray(T_cam_lidar, np.float64) @ T1
    cam = T[:3, :3].astype(np.float32) @ P[:, keep] + T[:3, 3:].astype(np.float32)
    return np.ascontiguousarray(cam.T)


class M3EDSequence:
    """One M3ED-layout sequence, opened lazily (picklable: worker processes reopen the files).

    Args:
      root: folder holding the three files.
      name: sequence name ``<seq>``.
      window_us: event window length (us), method.md §1: 100 ms.
      local_map_x, local_map_y: the LiDAR-frame crop box (metres), method.md §2.
    """

    def __init__(self, root: str | os.PathLike, name: str, *, window_us: int = 100_000,
                 local_map_x=(-1.0, 10.0), local_map_y=(-5.0, 5.0)):
        self.root = Path(root)
        self.name = name
        self.window_us = int(window_us)
        self.local_map_x = tuple(float(v) for v in local_map_x)
        self.local_map_y = tuple(float(v) for v in local_map_y)
        self.data_path = self.root / f"{name}_data.h5"
        self.pose_path = self.root / f"{name}_pose_gt.h5"
        self.map_path = self.root / f"{name}_global.pcd"
        for p in (self.data_path, self.pose_path, self.map_path):
            if not p.exists():
                raise FileNotFoundError(f"M3ED sequence {name!r}: file {p} does not exist")
        self._data = None
        self._pose = None
        self._map = None
        self._calib: dict[str, CameraCalib] = {}
        pose = self._pose_file()
        self.ts = np.asarray(h5util.read(h5util.dataset(pose, "ts")), np.int64)
        self.Ln_T_L0 = np.asarray(h5util.read(h5util.dataset(pose, "Ln_T_L0")), np.float64)
        if self.Ln_T_L0.shape != (len(self.ts), 4, 4):
            raise BadDataError(f"{self.pose_path}: Ln_T_L0 has shape {self.Ln_T_L0.shape}, expected "
                               f"({len(self.ts)}, 4, 4) to match ts")
        bad = ~np.isfinite(self.Ln_T_L0).all(axis=(1, 2))
        if bad.any():
            raise BadDataError(f"HDF5 file {self.pose_path}: Ln_T_L0 is not finite at pose "
                               f"{int(np.argmax(bad))} ({int(bad.sum())} poses); the pose file is "
                               "damaged")
        self._layout_ok: set[str] = set()

    # -- files ------------------------------------------------------------------------------
    def _data_file(self):
        if self._data is None:
            self._data = h5util.open_h5(self.data_path)
        return self._data

    def _pose_file(self):
        if self._pose is None:
            self._pose = h5util.open_h5(self.pose_path)
        return self._pose

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_data"] = state["_pose"] = state["_map"] = None
        return state

    def close(self) -> None:
        for f in (self._data, self._pose):
            if f is not None:
                f.close()
        self._data = self._pose = None

    # -- poses ------------------------------------------------------------------------------
    @property
    def num_poses(self) -> int:
        return len(self.ts)

    def check_index(self, index: int) -> int:
        return splits.check_pose_index(index, self.num_poses, self.name)

    # -- calibration ------------------------------------------------------------------------
    def calib(self, camera: str) -> CameraCalib:
        """Calibration of ``camera`` ("left" | "right"); T_cam_lidar maps LiDAR -> camera."""
        if camera not in CAMERAS:
            raise ValueError(f"camera must be one of {CAMERAS}, got {camera!r}")
        if camera not in self._calib:
            f = self._data_file()
            g = f"/prophesee/{camera}/calib/"
            intr = np.asarray(h5util.read(h5util.dataset(f, g + "intrinsics")), np.float64)
            res = np.asarray(h5util.read(h5util.dataset(f, g + "resolution"))).reshape(-1)
            coeffs = np.asarray(h5util.read(h5util.dataset(f, g + "distortion_coeffs")), np.float64)
            model = _as_str(h5util.read(h5util.dataset(f, g + "distortion_model")))
            T_left_lidar = np.asarray(
                h5util.read(h5util.dataset(f, "/ouster/calib/T_to_prophesee_left")), np.float64)
            if camera == "left":
                T = T_left_lidar
            else:  # right-camera points = inv(T_left_right) @ left-camera points
                T_left_right = np.asarray(h5util.read(h5util.dataset(f, g + "T_to_prophesee_left")),
                                          np.float64)
                T = np.linalg.inv(T_left_right) @ T_left_lidar
            self._calib[camera] = CameraCalib(intr.reshape(4), model, coeffs.reshape(-1),
                                              int(res[0]), int(res[1]), T)
        return self._calib[camera]

    # -- events -----------------------------------------------------------------------------
    def num_events(self, camera: str) -> int:
        return h5util.dataset(self._data_file(), f"/prophesee/{camera}/t").shape[0]

    def event_window(self, index: int, camera: str = "left") -> EventWindow:
        """Events with t in ``(ts[index] - window_us, ts[index]]``, read as slices only."""
        index = self.check_index(index)
        t_end = int(self.ts[index])
        return self.events_between(t_end - self.window_us, t_end, camera)

    def _event_datasets(self, camera: str):
        """(x, y, t, p, ms_map_idx) datasets of ``camera``, their layout checked once: 1-D, one
        length for x, y, t and p."""
        f = self._data_file()
        g = f"/prophesee/{camera}/"
        ds = [h5util.dataset(f, g + k) for k in ("x", "y", "t", "p", "ms_map_idx")]
        if camera not in self._layout_ok:
            lengths = {k: d.shape for k, d in zip("xytp", ds[:4])}
            if any(len(v) != 1 for v in lengths.values()) or len({v[0] for v in lengths.values()}) != 1:
                detail = ", ".join(f"{g}{k} {v}" for k, v in lengths.items())
                raise BadDataError(f"HDF5 file {self.data_path}: the event arrays differ in shape "
                                   f"({detail}); each needs one entry per event")
            if ds[4].ndim != 1:
                raise BadDataError(f"HDF5 file {self.data_path}: {g}ms_map_idx has shape "
                                   f"{ds[4].shape}, expected 1-D")
            self._layout_ok.add(camera)
        return ds

    def events_between(self, t_start: int, t_end: int, camera: str = "left") -> EventWindow:
        """Events with ``t_start < t <= t_end`` (us) of ``camera``, through the event gate: the
        slice of ``ms_map_idx`` used must be an index map into the arrays, bracket the window
        (the events just outside it lie outside in time), and the events read must be sorted,
        inside the sensor and of polarity 0/1; else BadDataError naming the file and key."""
        if camera not in CAMERAS:
            raise ValueError(f"camera must be one of {CAMERAS}, got {camera!r}")
        calib = self.calib(camera)
        x_ds, y_ds, t_ds, p_ds, ms = self._event_datasets(camera)
        g = f"/prophesee/{camera}/"
        where = f"HDF5 file {self.data_path}"
        n = t_ds.shape[0]
        # ms_map_idx[k] = index of the first event with t >= k ms; widen by 1 ms on each side so
        # an off-by-one in a file's convention cannot cut the window, then search exactly.
        lo_ms = max(0, t_start // 1000 - 1)
        hi_ms = t_end // 1000 + 2
        try:
            if lo_ms >= ms.shape[0]:
                a = b = n
            else:
                idx = check_index_map(h5util.read(ms, np.s_[lo_ms:hi_ms + 1]), n, name=where,
                                      label=g + "ms_map_idx", index_offset=lo_ms)
                a = int(idx[0])
                b = int(idx[-1]) if hi_ms < ms.shape[0] else n
            # one event more on each side: they show whether the map brackets the window
            a0, b1 = max(a - 1, 0), min(b + 1, n)
            t_all = np.asarray(h5util.read(t_ds, np.s_[a0:b1]))
            check_sorted(t_all, name=where, label=g + "t", index_offset=a0)
            if t_all.dtype.kind not in "iu":
                raise EventError(f"{where}: {g}t must hold integer microseconds, got dtype "
                                 f"{t_all.dtype}", "t")
            t_all = t_all.astype(np.int64)
            if (a > 0 and t_all[a - 1 - a0] > t_start) or (b < n and t_all[b - a0] <= t_end):
                k = a - 1 if a > 0 and t_all[a - 1 - a0] > t_start else b
                raise EventError(
                    f"{where}: {g}ms_map_idx does not match {g}t around the window "
                    f"({t_start}, {t_end}] us: event {k} at t = {t_all[k - a0]} lies inside it but "
                    f"outside the indexed range [{a}, {b}); rebuild ms_map_idx from t", "t", k)
            t = t_all[a - a0:b - a0]
            i0 = a + int(np.searchsorted(t, t_start, side="right"))
            i1 = a + int(np.searchsorted(t, t_end, side="right"))
            sl = np.s_[i0:i1]
            window = EventWindow(
                x=np.asarray(h5util.read(x_ds, sl)), y=np.asarray(h5util.read(y_ds, sl)),
                t=t[i0 - a:i1 - a], p=np.asarray(h5util.read(p_ds, sl)),
                t_start=int(t_start), t_end=int(t_end))
            check_events(window.x, window.y, window.t, window.p, calib.height, calib.width,
                         name=where, labels={k: g + k for k in "xytp"}, index_offset=i0)
        except EventError as err:
            raise BadDataError(str(err)) from None
        return window._replace(x=window.x.astype(np.int32), y=window.y.astype(np.int32),
                               p=window.p.astype(np.int8))

    # -- map --------------------------------------------------------------------------------
    def global_map(self) -> np.ndarray:
        """(N, 3) float32 map points in the L0 frame (read once, kept)."""
        return self._global_map_cols().T

    def _global_map_cols(self) -> np.ndarray:
        if self._map is None:  # (3, N) float32, so that R @ P is one BLAS call
            self._map = np.ascontiguousarray(read_pcd(self.map_path).T)
        return self._map

    def local_map(self, index: int, camera: str = "left") -> np.ndarray:
        """method.md §2: map points in the camera frame at pose ``index``, (M, 3) float32 metres.

        L0 -> Ln by ``Ln_T_L0[index]``, keep the LiDAR-frame crop box, then LiDAR -> camera."""
        index = self.check_index(index)
        return local_map_cols(self._global_map_cols(), self.Ln_T_L0[index],
                              self.calib(camera).T_cam_lidar, self.local_map_x, self.local_map_y)

    # -- grayscale --------------------------------------------------------------------------
    def has_grayscale(self, which: str = "left") -> bool:
        return f"/ovc/{which}/data" in self._data_file()

    def grayscale(self, index: int, which: str = "left") -> np.ndarray:
        """The OVC image nearest in time to pose ``index``: (H, W) uint8 (800 x 1280 in M3ED)."""
        index = self.check_index(index)
        f = self._data_file()
        ts = np.asarray(h5util.read(h5util.dataset(f, "/ovc/ts")), np.int64)
        data = h5util.dataset(f, f"/ovc/{which}/data")
        if len(ts) == 0:
            raise ValueError(f"{self.data_path}: /ovc/ts is empty")
        k = int(np.clip(np.searchsorted(ts, self.ts[index]), 1, len(ts) - 1)) if len(ts) > 1 else 0
        if len(ts) > 1 and abs(ts[k - 1] - self.ts[index]) <= abs(ts[k] - self.ts[index]):
            k -= 1
        img = np.asarray(h5util.read(data, k))
        return img[..., 0] if img.ndim == 3 else img
