"""A lazily read MVSEC sequence (method.md §13): DAVIS events, poses, and a map accumulated from the
Velodyne scans.

Conversions: event times seconds -> int64 microseconds since the first event of the sequence (the
same origin for the poses; the origin is kept in ``t0_s``), polarity -1/+1 -> 0/1. Poses
``/davis/left/pose`` are T_world_cam. The map: every scan's finite points are taken to the world by
``T_world_cam(nearest pose in time) @ T_cam_lidar`` and the union is voxel-downsampled (mean per
voxel). A local map is the world map in the camera frame at the pose, cropped with the same
LiDAR-frame box as M3ED (the box applied in the frame ``inv(T_cam_lidar) @ X_cam``).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from evloc_jax.data import h5util, splits
from evloc_jax.data.m3ed import local_map_cols
from evloc_jax.data.types import CameraCalib, EventWindow
from evloc_jax.errors import BadDataError
from evloc_jax.events.checks import EventError, check_events, check_sorted

EVENTS_KEY = "/davis/left/events"

# method.md §13: indoor_flying, left DAVIS (equidistant model), 346 x 260
DEFAULT_INTRINSICS = (226.38018519795807, 226.15002947047415, 173.6470807871759, 133.73271487507847)
DEFAULT_DISTORTION = (-0.048031442223833355, 0.011330957517194437, -0.055378166304281135,
                      0.021500973881459395)
DEFAULT_RESOLUTION = (346, 260)


# -- Kalibr YAML subset -----------------------------------------------------------------------
def _value(text: str):
    text = text.split("#", 1)[0].strip()
    if text.startswith("["):
        inner = text.strip("[]").strip()
        return [_value(v) for v in inner.split(",")] if inner else []
    try:
        return int(text)
    except ValueError:
        try:
            return float(text)
        except ValueError:
            return text.strip("'\"")


def parse_kalibr_yaml(text: str) -> dict[str, dict]:
    """The subset of a Kalibr camchain YAML that matters here: ``{camN: {key: value}}`` where a
    value is a scalar, an inline list, or a block of ``- [..]`` rows (a matrix as nested lists)."""
    out: dict[str, dict] = {}
    cam = key = None
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].rstrip()
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip())
        s = line.strip()
        if indent == 0 and s.endswith(":"):
            cam, key = s[:-1], None
            out[cam] = {}
        elif cam is not None and s.startswith("- ") and key is not None:
            out[cam].setdefault(key, [])
            out[cam][key].append(_value(s[2:]))
        elif cam is not None and re.match(r"^[A-Za-z_][\w]*:", s):
            k, v = s.split(":", 1)
            key = k.strip()
            out[cam][key] = _value(v) if v.strip() else []
    return out


def read_kalibr_calib(path: str | os.PathLike, camera: str = "cam0") -> dict:
    """intrinsics (4,), distortion_model, distortion_coeffs, resolution (w, h) and, when present,
    ``T_cam_lidar`` (key ``T_cam0_lidar`` / ``T_cam_lidar``) of one camera of a Kalibr YAML."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"calibration file {path} does not exist")
    cams = parse_kalibr_yaml(path.read_text())
    if camera not in cams:
        raise KeyError(f"calibration file {path} has no camera block {camera!r} "
                       f"(blocks: {sorted(cams)})")
    c = cams[camera]
    try:
        out = {"intrinsics": np.asarray(c["intrinsics"], np.float64),
               "distortion_model": str(c.get("distortion_model", "equidistant")),
               "distortion_coeffs": np.asarray(c["distortion_coeffs"], np.float64),
               "resolution": tuple(int(v) for v in c["resolution"])}
    except KeyError as err:
        raise KeyError(f"calibration file {path}: camera {camera!r} has no key {err}") from None
    for k in ("T_cam0_lidar", "T_cam_lidar"):
        if k in c:
            out["T_cam_lidar"] = np.asarray(c[k], np.float64).reshape(4, 4)
    return out


# -- map --------------------------------------------------------------------------------------
def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Mean of the points in each cubic voxel of side ``voxel`` metres: (N, 3) -> (M, 3), in the
    order of increasing voxel key (deterministic)."""
    points = np.asarray(points, np.float64)
    if voxel <= 0 or len(points) == 0:
        return points.astype(np.float32)
    ijk = np.floor(points / voxel).astype(np.int64)
    ijk -= ijk.min(axis=0)
    dims = ijk.max(axis=0) + 1
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    uniq, inv = np.unique(key, return_inverse=True)
    count = np.bincount(inv, minlength=len(uniq)).astype(np.float64)
    mean = np.stack([np.bincount(inv, points[:, k], len(uniq)) for k in range(3)], axis=1)
    return (mean / count[:, None]).astype(np.float32)


def accumulate_map(scans: np.ndarray, scan_ts: np.ndarray, pose_ts: np.ndarray,
                   T_world_cam: np.ndarray, T_cam_lidar: np.ndarray, *,
                   max_dt: float = 0.05) -> np.ndarray:
    """World points of a chunk of NaN-padded scans (S, P, >=3), each with the pose nearest in time
    (a scan farther than ``max_dt`` seconds from every pose is skipped). Returns (N, 3) float64."""
    j = np.clip(np.searchsorted(pose_ts, scan_ts), 1, len(pose_ts) - 1)
    j = np.where(np.abs(pose_ts[j - 1] - scan_ts) <= np.abs(pose_ts[j] - scan_ts), j - 1, j)
    ok = np.abs(pose_ts[j] - scan_ts) <= max_dt
    T = T_world_cam[j] @ T_cam_lidar  # (S, 4, 4) LiDAR -> world per scan
    xyz = scans[..., :3].astype(np.float64)
    world = np.einsum("sij,spj->spi", T[:, :3, :3], xyz) + T[:, None, :3, 3]
    valid = np.isfinite(xyz).all(axis=-1) & ok[:, None]
    return world[valid]


class MVSECSequence:
    """One MVSEC sequence (``<seq>_data.hdf5`` + ``<seq>_gt.hdf5``), left DAVIS camera.

    Args:
      data_path, gt_path: the two HDF5 files.
      calib: a Kalibr YAML path, or a dict like :func:`read_kalibr_calib` returns, or None for the
        method.md defaults (indoor_flying left).
      T_cam_lidar: (4, 4) Velodyne -> DAVIS; overrides the YAML. Needed for the map only.
      voxel: map voxel size (metres); window_us: event window; undistort: undistort event pixels
        (equidistant model) and keep the pinhole intrinsics.
    """

    def __init__(self, data_path, gt_path, *, calib=None, T_cam_lidar=None, voxel: float = 0.05,
                 window_us: int = 100_000, local_map_x=(-1.0, 10.0), local_map_y=(-5.0, 5.0),
                 undistort: bool = False, coarse_step: int = 4096):
        self.data_path, self.gt_path = Path(data_path), Path(gt_path)
        self.name = self.data_path.name.replace("_data.hdf5", "")
        if isinstance(calib, (str, os.PathLike)):
            calib = read_kalibr_calib(calib)
        calib = dict(calib or {})
        self.intrinsics = np.asarray(calib.get("intrinsics", DEFAULT_INTRINSICS), np.float64)
        self.distortion_model = calib.get("distortion_model", "equidistant")
        self.distortion_coeffs = np.asarray(calib.get("distortion_coeffs", DEFAULT_DISTORTION))
        self.width, self.height = calib.get("resolution", DEFAULT_RESOLUTION)
        T = T_cam_lidar if T_cam_lidar is not None else calib.get("T_cam_lidar")
        self.T_cam_lidar = None if T is None else np.asarray(T, np.float64).reshape(4, 4)
        self.voxel, self.window_us, self.undistort = float(voxel), int(window_us), bool(undistort)
        self.local_map_x, self.local_map_y = tuple(local_map_x), tuple(local_map_y)
        self.coarse_step = int(coarse_step)
        self._data = h5util.open_h5(self.data_path)
        gt = h5util.open_h5(self.gt_path)
        self.T_world_cam = np.asarray(h5util.read(h5util.dataset(gt, "/davis/left/pose")), np.float64)
        pose_ts_s = np.asarray(h5util.read(h5util.dataset(gt, "/davis/left/pose_ts")), np.float64)
        gt.close()
        ev = h5util.dataset(self._data, "/davis/left/events")
        if ev.ndim != 2 or ev.shape[1] != 4:
            raise ValueError(f"{self.data_path}: /davis/left/events has shape {ev.shape}, "
                             f"expected (N, 4) x, y, t, p")
        self._coarse = np.asarray(h5util.read(ev, np.s_[::self.coarse_step, 2]), np.float64)
        try:  # the coarse index must be sorted and finite, or the window search is wrong
            check_sorted(self._coarse, name=f"HDF5 file {self.data_path}",
                         label=f"{EVENTS_KEY}[::{self.coarse_step}, 2] (t)",
                         index_of=lambda i: int(i) * self.coarse_step)
        except EventError as err:
            raise BadDataError(str(err)) from None
        for key, a in (("/davis/left/pose", self.T_world_cam), ("/davis/left/pose_ts", pose_ts_s)):
            if not np.isfinite(a).all():
                raise BadDataError(f"HDF5 file {self.gt_path}: {key} holds non-finite values; "
                                   "the ground-truth file is damaged")
        self.t0_s = float(self._coarse[0]) if len(self._coarse) else 0.0
        self.ts = np.round((pose_ts_s - self.t0_s) * 1e6).astype(np.int64)
        self.pose_ts_s = pose_ts_s
        self._map = None
        self._map_cols = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_data"] = None
        return state

    def _file(self):
        if self._data is None:
            self._data = h5util.open_h5(self.data_path)
        return self._data

    @property
    def num_poses(self) -> int:
        return len(self.ts)

    def check_index(self, index: int) -> int:
        return splits.check_pose_index(index, self.num_poses, self.name)

    def calib(self, camera: str = "left") -> CameraCalib:
        if camera != "left":
            raise ValueError(f"MVSEC: only the left DAVIS camera is supported, got {camera!r}")
        T = self.T_cam_lidar if self.T_cam_lidar is not None else np.eye(4)
        model = "none" if self.undistort else self.distortion_model
        return CameraCalib(self.intrinsics, model, self.distortion_coeffs, int(self.width),
                           int(self.height), T)

    def event_window(self, index: int, camera: str = "left") -> EventWindow:
        """Events with t in ``(ts[index] - window_us, ts[index]]`` (us since the first event)."""
        self.calib(camera)
        index = self.check_index(index)
        t_end = int(self.ts[index])
        t_start = t_end - self.window_us
        ev = h5util.dataset(self._file(), "/davis/left/events")
        lo_s, hi_s = self.t0_s + t_start * 1e-6, self.t0_s + t_end * 1e-6
        k0 = max(int(np.searchsorted(self._coarse, lo_s, side="left")) - 1, 0)
        k1 = int(np.searchsorted(self._coarse, hi_s, side="right"))
        a, b = k0 * self.coarse_step, min(k1 * self.coarse_step + 1, ev.shape[0])
        block = np.asarray(h5util.read(ev, np.s_[a:b]), np.float64)
        where = f"HDF5 file {self.data_path}"
        try:  # the event gate, on the raw block: times sorted and finite, then the window
            check_sorted(block[:, 2], name=where, label=f"{EVENTS_KEY}[:, 2] (t)", index_offset=a)
        except EventError as err:
            raise BadDataError(str(err)) from None
        t = np.round((block[:, 2] - self.t0_s) * 1e6).astype(np.int64)
        i0 = int(np.searchsorted(t, t_start, side="right"))
        i1 = int(np.searchsorted(t, t_end, side="right"))
        block, t = block[i0:i1], t[i0:i1]
        x, y = block[:, 0], block[:, 1]
        labels = {"x": f"{EVENTS_KEY}[:, 0] (x)", "y": f"{EVENTS_KEY}[:, 1] (y)",
                  "t": f"{EVENTS_KEY}[:, 2] (t)", "p": f"{EVENTS_KEY}[:, 3] (p)"}
        pol = block[:, 3]
        bad = (pol != 1) & (pol != -1)
        if bad.any():
            k = int(np.argmax(bad))
            raise BadDataError(f"{where}: {int(bad.sum())} event(s) with {labels['p']} other than "
                               f"-1 or +1 (first at index {a + i0 + k}: {pol[k]!r}); MVSEC events "
                               "carry p in {-1, +1}")
        try:
            if self.undistort:  # undistorted below; only finiteness matters here
                check_events(np.zeros(len(t), np.int32), np.zeros(len(t), np.int32), t,
                             np.zeros(len(t), np.int8), 1, 1, name=where, labels=labels,
                             index_offset=a + i0)
                for key, col in (("x", x), ("y", y)):
                    if not np.isfinite(col).all():
                        k = int(np.argmax(~np.isfinite(col)))
                        raise EventError(f"{where}: {labels[key]} is not finite at index "
                                         f"{a + i0 + k}", key)
            else:
                check_events(x, y, t, (pol > 0).astype(np.int8), self.height, self.width,
                             name=where, labels=labels, index_offset=a + i0)
        except EventError as err:
            raise BadDataError(str(err)) from None
        if self.undistort and len(block):
            uv = undistort_events(np.stack([x, y], 1), self.intrinsics, self.distortion_coeffs,
                                  self.distortion_model)
            x, y = np.floor(uv[:, 0]), np.floor(uv[:, 1])
            inside = (x >= 0) & (x < self.width) & (y >= 0) & (y < self.height)
            block, t, x, y = block[inside], t[inside], x[inside], y[inside]
        return EventWindow(x.astype(np.int32), y.astype(np.int32), t,
                           (block[:, 3] > 0).astype(np.int8), t_start, t_end)

    def world_map(self, *, chunk: int = 64) -> np.ndarray:
        """(N, 3) float32 accumulated, voxel-downsampled world map (computed once, kept)."""
        if self._map is None:
            if self.T_cam_lidar is None:
                raise ValueError(f"MVSEC {self.name}: the camera-LiDAR extrinsic is needed for the "
                                 f"map: pass T_cam_lidar or a calibration YAML with T_cam0_lidar")
            f = self._file()
            scans = h5util.dataset(f, "/velodyne/scans")
            sts = np.asarray(h5util.read(h5util.dataset(f, "/velodyne/scans_ts")), np.float64)
            parts = []
            for s in range(0, scans.shape[0], chunk):
                block = np.asarray(h5util.read(scans, np.s_[s:s + chunk]), np.float32)
                w = accumulate_map(block, sts[s:s + chunk], self.pose_ts_s, self.T_world_cam,
                                   self.T_cam_lidar)
                parts.append(voxel_downsample(w, self.voxel))
            pts = np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)
            self._map = voxel_downsample(pts, self.voxel)
        return self._map

    def local_map(self, index: int, camera: str = "left") -> np.ndarray:
        """The map in the camera frame at pose ``index``, LiDAR-frame crop box: (M, 3) float32."""
        self.calib(camera)
        index = self.check_index(index)
        if self._map_cols is None:
            self._map_cols = np.ascontiguousarray(self.world_map().T)
        T_lidar_world = np.linalg.inv(self.T_cam_lidar) @ np.linalg.inv(self.T_world_cam[index])
        return local_map_cols(self._map_cols, T_lidar_world, self.T_cam_lidar, self.local_map_x,
                              self.local_map_y)

    def grayscale(self, index: int, which: str = "left") -> np.ndarray:
        """The DAVIS frame nearest in time to pose ``index``: (260, 346) uint8."""
        index = self.check_index(index)
        f = self._file()
        ts = np.asarray(h5util.read(h5util.dataset(f, "/davis/left/image_raw_ts")), np.float64)
        k = int(np.argmin(np.abs(ts - self.pose_ts_s[index])))
        return np.asarray(h5util.read(h5util.dataset(f, "/davis/left/image_raw"), k))


def undistort_events(uv: np.ndarray, intrinsics, coeffs, model: str = "equidistant") -> np.ndarray:
    """Undistorted pixel coordinates (N, 2) float64 (pinhole with the same intrinsics), through
    ``geometry.camera.undistort_pixels`` (OpenCV)."""
    from evloc_jax.geometry.camera import Intrinsics, undistort_pixels

    intr = Intrinsics(*(float(v) for v in intrinsics))
    return np.asarray(undistort_pixels(np.asarray(uv, np.float64), intr, np.asarray(coeffs),
                                       model=model), np.float64)
