"""Sample assembly (method.md §1, 4-7): event frame + depth input + target flow + mask + intrinsics.

:func:`assemble` is the pure part (arrays in, arrays out): augment at full resolution (mirror,
then rotation), crop (the principal point moves by the offset), then compute the initial-pose
filtered depth and the target flow with ``geometry.flow_target.target_flow``.
:class:`SampleSource` reads a split of a dataset (M3ED layout or MVSEC) through the readers and
the cache, and is the source of the input pipeline.

The depth and target flow are computed on the crop with the crop's intrinsics (the same
computation the OAM's target recomputation in training does).
A view whose initial-pose depth input is empty inside the crop raises :class:`EmptyViewError`
from :func:`assemble`; the source turns it into a flagged sample (``view_ok`` False, mask all
False) so that training skips it through the mask and evaluation counts it.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from evloc_jax.data import augment, cache
from evloc_jax.data.pipeline import sample_rng
from evloc_jax.data.splits import (
    SampleId,
    draw_perturbations,
    load_test_perturbations,
    make_test_ids,
    read_perturbation_file,
    train_ids,
    train_perturbation,
    val_share_ids,
)
from evloc_jax.errors import MissingInputError
from evloc_jax.geometry.depth import MAX_DEPTH, OCCLUSION_KERNEL, OCCLUSION_THRESHOLD, pad_rows

SPLITS = ("train", "val", "test")


def split_sequences(cfg, split: str) -> list[str]:
    """The sequences a split of ``cfg`` (a DataConfig) reads; ValueError when it has none."""
    if split == "test":
        if not cfg.test_sequence:
            raise ValueError("data.test_sequence is empty: name the sequence to test on")
        return [cfg.test_sequence]
    if split == "val" and cfg.val_sequence:
        return [cfg.val_sequence]
    if split == "val" and not cfg.val_share > 0:
        raise ValueError("no validation split: set data.val_sequence (a sequence of its own) or "
                         "data.val_share (the last share of each training sequence)")
    if not cfg.train_sequences:
        raise ValueError("data.train_sequences is empty: name the sequences to train on")
    return list(cfg.train_sequences)


class EmptyViewError(ValueError):
    """No map point is visible from the initial pose inside the crop: a skippable sample."""


def assemble(frame: np.ndarray, points: np.ndarray, intr, S: np.ndarray, *, crop, offset,
             do_mirror: bool = False, angle: float = 0.0, max_depth: float = MAX_DEPTH,
             kernel: int = OCCLUSION_KERNEL, threshold: float = OCCLUSION_THRESHOLD,
             points_size: int | None = None) -> dict[str, np.ndarray]:
    """One sample from full-resolution inputs.

    Args:
      frame: (H, W, C) float32 event frame (or grayscale), in [0, 1].
      points: (N, 3) local map in the true camera frame, metres.
      intr: [fx, fy, cx, cy] of the full-resolution camera, pixels.
      S: (4, 4) perturbation (initial camera -> true camera; X_init = S^-1 X_true).
      crop: (h, w); offset: (top, left) of the crop.
      do_mirror, angle: augmentation (mirror first, then rotation by ``angle`` radians about z).
      points_size: when given, also return the augmented points padded to this many rows
        (``points`` (P, 3), ``valid`` (P,)), which the OAM needs to recompute targets; points
        behind the camera are dropped first; more than P points left is a ValueError.
    Returns: events (h, w, C) float32, depth (h, w, 1) float32 = filtered depth / max_depth, flow
      (h, w, 2) float32 pixels, mask (h, w) bool, intrinsics (4,) float32 of the crop (after
      augmentation), perturbation (4, 4) float32 [, points, valid].
    The depth and the flow are computed on the crop itself with the crop's intrinsics: exactly
    what the OAM target recomputation does, so both agree.
    Raises: EmptyViewError when the depth input is empty inside the crop.
    """
    from evloc_jax.geometry.camera import Intrinsics
    from evloc_jax.geometry.camera import crop as crop_intrinsics
    from evloc_jax.geometry.flow_target import target_flow

    frame = np.asarray(frame, np.float32)
    intr = np.asarray(intr, np.float64)
    if do_mirror:
        frame, points, intr = augment.mirror(frame, points, intr)
    frame, points, intr = augment.rotate(frame, points, intr, angle)
    top, left = int(offset[0]), int(offset[1])
    ch, cw = int(crop[0]), int(crop[1])
    intr_crop = np.array(crop_intrinsics(Intrinsics(*intr), top, left), np.float32)
    n = len(points)
    pts, valid = pad_rows([points])
    ft = target_flow(pts[0], valid[0], np.asarray(S, np.float32), Intrinsics(*intr_crop),
                     ch, cw, kernel=int(kernel), threshold=float(threshold))
    depth = np.asarray(ft.depth)
    if not (depth > 0).any():
        raise EmptyViewError(f"no map point is visible from the initial pose inside the "
                             f"{ch}x{cw} crop ({n} points in the local map)")
    out = {
        "events": np.ascontiguousarray(frame[top:top + ch, left:left + cw]),
        "depth": (depth / np.float32(max_depth)).astype(np.float32)[..., None],
        "flow": np.asarray(ft.flow, np.float32),
        "mask": np.asarray(ft.mask, bool),
        "intrinsics": intr_crop,
        "perturbation": np.asarray(S, np.float32),
    }
    if points_size is not None:
        out["points"], out["valid"] = pad_points(points, points_size)
    return out


def pad_points(points: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Points with z > 0 padded to (size, 3) float32 and a (size,) bool validity mask."""
    points = np.asarray(points, np.float32)
    points = points[points[:, 2] > 0]
    if len(points) > size:
        raise ValueError(f"the local map has {len(points)} points in front of the camera, more "
                         f"than points_size={size}: raise points_size")
    out, valid = pad_rows([points], size)
    return out[0], valid[0]


@functools.cache
def _batched_representation(name: str, height: int, width: int):
    import jax

    from evloc_jax.events.normalize import normalize
    from evloc_jax.events.registry import get_representation

    fn = get_representation(name).fn

    def one(x, y, t, p, valid, t_origin):
        return fn(x, y, t, p, height=height, width=width, valid=valid, t_origin=t_origin)

    return jax.jit(lambda *a: normalize(jax.vmap(one)(*a)))


def event_frames(windows, representation: str, height: int, width: int, *,
                 chunk: int | None = None) -> np.ndarray:
    """(B, H, W, C) float32 normalised frames of B event windows in one batched call.

    Every window is padded to the bucket of the largest one (times relative to its own window
    start ``t_start``), the batch is padded to ``chunk`` windows with empty ones (so one
    compilation serves every chunk of a bucket), and the representation is jax.vmap-ed over it.
    Each window passes the event gate on the host first (``events.checks.check_events``;
    BadDataError): the jitted representation cannot check its inputs."""
    from evloc_jax.errors import BadDataError
    from evloc_jax.events.checks import EventError, check_events
    from evloc_jax.events.windows import bucket_size, pad_events

    windows = list(windows)
    for k, w in enumerate(windows):
        try:
            check_events(w.x, w.y, w.t, w.p, height, width, name=f"event window {k} "
                         f"({w.t_start}, {w.t_end}] us")
        except EventError as err:
            raise BadDataError(str(err)) from None
    b = len(windows)
    chunk = max(b, chunk or b)
    size = bucket_size(max(len(w.t) for w in windows))
    pads = [pad_events(w.x, w.y, w.t, w.p, size, t_start=w.t_start) for w in windows]
    empty = pad_events(np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0, np.int64),
                       np.zeros(0, np.int32), size, t_start=0)
    pads += [empty] * (chunk - b)
    args = [np.stack([getattr(pw, k) for pw in pads]) for k in ("x", "y", "t", "p", "valid")]
    t_origin = np.array([pw.t_origin for pw in pads], np.float32)
    frames = _batched_representation(representation, int(height), int(width))(*args, t_origin)
    return np.asarray(frames)[:b]


def event_frame(window, representation: str, height: int, width: int) -> tuple[np.ndarray, bool]:
    """(H, W, C) float32 normalised frame of one event window (the same computation as the
    batched preprocessing), and whether the window was empty (valid: an all-zero frame, flagged)."""
    if len(window.t) == 0:
        from evloc_jax.events.registry import get_representation

        return np.zeros((height, width, get_representation(representation).channels),
                        np.float32), True
    return event_frames([window], representation, height, width)[0], False


def open_sequence(cfg, name: str):
    """The reader of one sequence of ``cfg`` (a DataConfig or an object with the same fields)."""
    root = Path(cfg.root)
    if cfg.dataset == "m3ed":
        from evloc_jax.data.m3ed import M3EDSequence

        return M3EDSequence(root, name, window_us=cfg.window_us, local_map_x=cfg.local_map_x,
                            local_map_y=cfg.local_map_y)
    if cfg.dataset == "mvsec":
        from evloc_jax.data.mvsec import MVSECSequence

        yaml = root / f"{name}_calib.yaml"
        return MVSECSequence(root / f"{name}_data.hdf5", root / f"{name}_gt.hdf5",
                             calib=yaml if yaml.exists() else None, window_us=cfg.window_us,
                             local_map_x=cfg.local_map_x, local_map_y=cfg.local_map_y)
    raise ValueError(f"data.dataset must be 'm3ed' or 'mvsec', got {cfg.dataset!r}")


def perturbation_path(cfg) -> Path:
    """The test perturbation CSV: ``data.test_perturbations``, or when that is empty
    ``<cache_dir or root>/<test_sequence>_<camera>_init_poses_seed<seed>_<rot>_<trans>.csv``
    (generated once from ``perturbation_seed`` and kept)."""
    if cfg.test_perturbations:
        return Path(cfg.test_perturbations)
    folder = Path(cfg.cache_dir or cfg.root)
    return folder / (f"{cfg.test_sequence}_{cfg.test_camera}_init_poses_seed{cfg.perturbation_seed}"
                     f"_{cfg.max_rot_deg:.2f}_{cfg.max_trans:.2f}.csv")


class SampleSource:
    """The samples of one split ("train" | "test") of ``cfg`` for :class:`pipeline.Loader`.

    Training: perturbation, crop offset, mirror and rotation from the sample's rng. Test: row k of
    the perturbation CSV, centred crop, no augmentation. Cached event frames and local maps
    (``evloc preprocess``) are used when present in ``cfg.cache_dir``.
    ``points_size``: also deliver the augmented local map as ``points`` (P, 3) + ``valid`` (P,)
    (the OAM recomputes its targets from them).
    Extra keys per sample: sample_id, sequence_id (index into ``self.sequences``), camera_id (0 left,
    1 right), pose_index, n_events, events_empty, view_ok.
    """

    def __init__(self, cfg, split: str, *, points_size: int | None = None):
        self.points_size = points_size
        if split not in SPLITS:
            raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
        self.cfg, self.split = cfg, split
        if getattr(cfg, "cache_dir", None):
            cache.check_settings(cfg)
        self.sequences = split_sequences(cfg, split)
        self._readers = {}
        counts = {s: self.reader(s).num_poses for s in self.sequences}
        box = dict(max_rot_deg=cfg.max_rot_deg, max_trans=cfg.max_trans, max_z=cfg.max_z)
        self.perturbations = None
        if split == "train":
            self.ids = train_ids(counts, list(cfg.train_cameras), cfg.margin, cfg.val_share)
        elif split == "test":
            s = cfg.test_sequence
            if cfg.test_perturbations and not Path(cfg.test_perturbations).is_file():
                raise MissingInputError(
                    f"data.test_perturbations = {cfg.test_perturbations!r} does not exist; a named "
                    "file is only read (a typo must not make new perturbations): fix the path, or "
                    "set data.test_perturbations = '' to generate one from "
                    "data.perturbation_seed under data.cache_dir (or data.root)")
            self.ids = make_test_ids(s, counts[s], cfg.test_camera, cfg.margin)
            self.perturbations = load_test_perturbations(
                perturbation_path(cfg), len(self.ids), seed=cfg.perturbation_seed, **box)
        else:
            if cfg.val_sequence:
                s = cfg.val_sequence
                self.ids = make_test_ids(s, counts[s], cfg.val_camera, cfg.margin)
            else:
                self.ids = val_share_ids(counts, cfg.val_camera, cfg.margin, cfg.val_share)
            self.perturbations = (read_perturbation_file(cfg.val_perturbations, len(self.ids))
                                  if cfg.val_perturbations else
                                  draw_perturbations(len(self.ids), seed=cfg.perturbation_seed + 1,
                                                     **box))

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_readers"] = {}
        return state

    def reader(self, name: str):
        if name not in self._readers:
            self._readers[name] = open_sequence(self.cfg, name)
        return self._readers[name]

    def __len__(self) -> int:
        return len(self.ids)

    def inputs(self, sid: SampleId):
        """Full-resolution (frame, points, intrinsics, n_events, empty) of one sample id."""
        cfg, seq = self.cfg, self.reader(sid.sequence)
        calib = seq.calib(sid.camera)
        rep = cfg.representation
        cache_dir = getattr(cfg, "cache_dir", None)
        frame_path = map_path = None
        if cache_dir:
            frame_path = cache.item_path(cache_dir, sid.sequence, sid.camera, f"frames_{rep}",
                                         sid.index)
            map_path = cache.item_path(cache_dir, sid.sequence, sid.camera, "local_map", sid.index)
        n_events = -1
        if rep == "grayscale":
            import cv2

            img = seq.grayscale(sid.index)
            if img.shape != (calib.height, calib.width):
                img = cv2.resize(img, (calib.width, calib.height), interpolation=cv2.INTER_AREA)
            frame, empty = (img.astype(np.float32) / 255.0)[..., None], False
        elif frame_path is not None and frame_path.exists():
            from evloc_jax.events.registry import get_representation

            frame = cache.load_frame(frame_path, (calib.height, calib.width,
                                                  get_representation(rep).channels))
            empty = not frame.any()
        else:
            window = seq.event_window(sid.index, sid.camera)
            n_events = len(window.t)
            frame, empty = event_frame(window, rep, calib.height, calib.width)
        if map_path is not None and map_path.exists():
            points = cache.load_points(map_path).astype(np.float32)
        else:
            points = seq.local_map(sid.index, sid.camera)
        return frame, points, calib.intrinsics, n_events, empty

    def get(self, k: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        cfg, sid = self.cfg, self.ids[k]
        from evloc_jax.geometry.se3 import params_to_transform

        frame, points, intr, n_events, empty = self.inputs(sid)
        h, w = frame.shape[:2]
        if self.split == "train":
            params = train_perturbation(rng, cfg.max_rot_deg, cfg.max_trans, cfg.max_z)
            offset = augment.crop_offset(h, w, cfg.crop, rng)
            do_mirror, angle = (augment.draw(rng, cfg.mirror_p, cfg.rotate_deg) if cfg.augment
                                else (False, 0.0))
        else:
            params = self.perturbations[k]
            offset = augment.crop_offset(h, w, cfg.crop, None)
            do_mirror, angle = False, 0.0
        S = np.asarray(params_to_transform(np.asarray(params, np.float32)), np.float32)
        return self._assemble(k, sid, frame, points, intr, n_events, empty, S, offset, do_mirror, angle)

    def _assemble(self, k, sid, frame, points, intr, n_events, empty, S, offset, do_mirror, angle):
        cfg = self.cfg
        try:
            out = assemble(frame, points, intr, S, crop=cfg.crop, offset=offset,
                           do_mirror=do_mirror, angle=angle, max_depth=cfg.max_depth,
                           kernel=cfg.occlusion_kernel, threshold=cfg.occlusion_threshold,
                           points_size=self.points_size)
            view_ok = True
        except EmptyViewError:
            ch, cw = cfg.crop
            out = {"events": np.zeros((ch, cw, frame.shape[-1]), np.float32),
                   "depth": np.zeros((ch, cw, 1), np.float32),
                   "flow": np.zeros((ch, cw, 2), np.float32), "mask": np.zeros((ch, cw), bool),
                   "intrinsics": np.zeros(4, np.float32), "perturbation": S}
            if self.points_size is not None:
                out["points"] = np.zeros((self.points_size, 3), np.float32)
                out["valid"] = np.zeros(self.points_size, bool)
            view_ok = False
        out.update(sample_id=np.int64(k), sequence_id=np.int64(self.sequences.index(sid.sequence)),
                   camera_id=np.int64(0 if sid.camera == "left" else 1),
                   pose_index=np.int64(sid.index), n_events=np.int64(n_events),
                   events_empty=np.bool_(empty), view_ok=np.bool_(view_ok))
        return out

    def sample(self, k: int, epoch: int = 0, seed: int | None = None) -> dict[str, np.ndarray]:
        """Sample k as the pipeline would deliver it in ``epoch`` (seed: cfg.shuffle_seed)."""
        seed = self.cfg.shuffle_seed if seed is None else seed
        return self.get(k, sample_rng(seed, epoch, k))


def make_loader(cfg, split: str, *, points_size: int | None = None, worker: str = "thread"):
    """The :class:`pipeline.Loader` of a split: training shuffles with ``cfg.shuffle_seed`` and
    drops the last partial batch; test keeps the order and pads the last batch
    (``batch["batch_valid"]``)."""
    from evloc_jax.data.pipeline import Loader

    train = split == "train"
    return Loader(SampleSource(cfg, split, points_size=points_size), cfg.batch_size,
                  seed=cfg.shuffle_seed, shuffle=train, drop_remainder=train,
                  num_workers=cfg.num_workers, worker=worker)
