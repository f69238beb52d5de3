"""Shared test helpers: the authors' fixtures, small files written by hand, tiny configs, models
and checkpoints. Test modules import them from here (``from conftest import ...``), never from
each other.

Files from the authors live in ``../shared`` beside the checkout (never copied into the repo). A
test that needs one asks for ``shared_file``: on a user's fresh clone without ``../shared`` it
skips with the reason, and under ``CI=true`` (where ``../shared`` always exists) it fails, so no
check is ever skipped silently. ``EVLOC_SHARED`` may point elsewhere.
"""

from __future__ import annotations

import atexit
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import NamedTuple

import flax.linen as nn
import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evloc_jax.config import config_from_dict
from evloc_jax.data.pcd import write_pcd

# One XLA compilation cache for a pytest run, here and in the processes the tests start (they
# inherit the variable): many tests compile the same tiny training and evaluation steps, a
# resumed run compiles its step again, and compiling, not running, is most of their time on a
# small CPU. A fresh folder per run, so an entry never outlives the code that wrote it.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="evloc-jax-test-xla-")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_dir() -> Path:
    return Path(os.environ.get("EVLOC_SHARED", REPO_ROOT.parent / "shared"))


@pytest.fixture
def shared_file():
    """Return a function ``rel -> Path`` for a file under ``../shared`` (skip or fail if absent)."""

    def get(rel: str) -> Path:
        path = shared_dir() / rel
        if path.exists():
            return path
        reason = f"{path} is missing (the authors' fixtures live in ../shared beside the checkout)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(reason + "; CI always has it, so this is an error")
        pytest.skip(reason)

    return get


MODEL = {"feature_dim": 32, "hidden_dim": 16, "context_dim": 16, "corr_levels": 2, "corr_radius": 2}


def toml_value(v):
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return repr(v)


def write_toml(path: Path, sections: dict) -> Path:
    lines = []
    for name, values in sections.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {toml_value(v)}" for k, v in values.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def dense_oracle(max_depth: float):
    """Flow of every depth pixel to where its 3D point lands in the true camera, in plain numpy:
    the depth input was projected at ``S_view`` (relative to the initial camera; the identity in
    a first pass), so a pixel's point X_view maps to X_true = S S_view^-1 X_view (method.md §5),
    + 0.5 px so that the truncation of method.md §10 rounds to the nearest pixel."""

    def predict(inputs):
        out = np.zeros(inputs["depth"].shape[:3] + (2,), np.float32)
        for j in range(len(out)):
            fx, fy, cx, cy = inputs["intrinsics"][j].astype(np.float64)
            z = inputs["depth"][j, ..., 0].astype(np.float64) * max_depth
            v, u = np.nonzero(z > 0)
            X = np.stack([(u - cx) / fx * z[v, u], (v - cy) / fy * z[v, u], z[v, u]], -1)
            S = inputs["perturbation"][j].astype(np.float64) @ np.linalg.inv(inputs["S_view"][j])
            Y = X @ S[:3, :3].T + S[:3, 3]
            out[j, v, u, 0] = fx * Y[:, 0] / Y[:, 2] + cx - u + 0.5
            out[j, v, u, 1] = fy * Y[:, 1] / Y[:, 2] + cy - v + 0.5
        return out

    return predict


def angle_deg(R):
    return np.degrees(np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


def perturbation_matrices(path):
    from evloc_jax.geometry.se3 import params_to_transform, read_perturbations

    return np.asarray(params_to_transform(np.asarray(read_perturbations(path), np.float32)), np.float64)


def random_checkpoint(cfg, directory: Path, seed: int = 0):
    """An orbax checkpoint (training.checkpoint layout) of a tiny randomly initialised network
    (models.init_variables draws on the host: no compiled init)."""
    import jax
    import jax.numpy as jnp
    import optax

    from evloc_jax.models import EventDepthRAFT, init_variables
    from evloc_jax.training.checkpoint import Checkpointer
    from evloc_jax.training.state import TrainState

    model = EventDepthRAFT(cfg.model)
    variables = init_variables(model, jax.random.PRNGKey(seed))
    tx = optax.sgd(1e-3)
    state = TrainState(step=jnp.zeros((), jnp.int32), params=variables["params"],
                       batch_stats=variables["batch_stats"], opt_state=tx.init(variables["params"]),
                       rng=jnp.zeros(2, jnp.uint32), tx=tx)
    Checkpointer(directory / "checkpoints").save(state, config=cfg)
    return model, variables


class Output(NamedTuple):
    flow_up: jax.Array  # (iters, B, H, W, 2)
    flow_low: jax.Array  # (B, H/8, W/8, 2)
    aux: jax.Array | None  # (iters, B, 6)


class StandIn(nn.Module):
    """conv features (with batch norm and dropout) + an iterated residual flow update."""

    features: int = 8
    oam: bool = False

    @nn.compact
    def __call__(self, depth, events, iters: int = 2, train: bool = False):
        x = jnp.concatenate([2 * depth - 1, 2 * events - 1], axis=-1)
        x = nn.Conv(self.features, (3, 3))(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9)(x)
        x = nn.relu(x)
        x = nn.Dropout(0.1, deterministic=not train)(x)
        update = nn.Conv(2, (3, 3), name="update")
        head = nn.Dense(6, name="aux")
        flow = jnp.zeros(x.shape[:-1] + (2,), x.dtype)
        flows, auxs = [], []
        for _ in range(iters):
            flow = jax.lax.stop_gradient(flow)
            flow = flow + update(jnp.concatenate([x, flow], axis=-1))
            flows.append(flow)
            auxs.append(0.01 * jnp.tanh(head(jnp.mean(x, axis=(1, 2)))))
        b, h, w, _ = flow.shape
        low = flow.reshape(b, h // 8, 8, w // 8, 8, 2).mean(axis=(2, 4)) / 8
        aux = jnp.stack(auxs) if self.oam else None
        return Output(jnp.stack(flows), low, aux)


def tiny_config(**sections):
    """A Config for 16x24 inputs, 2 event channels, batch 2."""
    raw = {
        "seed": 0,
        "data": {"crop": [16, 24], "batch_size": 2},
        "train": {"lr": 1e-2, "iters": 3, "epochs": 2, "log_every": 1, "schedule": "constant",
                  "weight_decay": 0.0},
        "localize": {"iters": 3},
    }
    for name, values in sections.items():
        raw.setdefault(name, {}).update(values)
    return config_from_dict(raw, "<tiny test config>")


def synthetic_batches(n: int, batch_size: int = 2, height: int = 16, width: int = 24,
                      channels: int = 2, seed: int = 0) -> list[dict]:
    """Batches whose target flow is a smooth function of the inputs (learnable)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        depth = rng.uniform(0, 1, (batch_size, height, width, 1)).astype(np.float32)
        events = rng.uniform(0, 1, (batch_size, height, width, channels)).astype(np.float32)
        flow = np.concatenate([3 * depth - 1.0, 2 * events[..., :1]], axis=-1).astype(np.float32)
        mask = rng.uniform(0, 1, (batch_size, height, width)) > 0.3
        out.append({"depth": depth, "events": events, "flow": flow, "mask": mask})
    return out


class ListIterator:
    """An endless iterator over a list of batches with a JSON-able state (the protocol of
    evloc_jax.data.pipeline.Loader: state() / restore(dict))."""

    def __init__(self, batches):
        self.batches = batches
        self.position = 0

    def __iter__(self):
        return self

    def __next__(self):
        batch = self.batches[self.position % len(self.batches)]
        self.position += 1
        return batch

    def __len__(self):
        return len(self.batches)

    def state(self) -> dict:
        return {"position": self.position}

    def restore(self, state: dict) -> None:
        self.position = int(state["position"])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def make_T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def write_tiny_m3ed(root, name="tiny", n_events=5000, with_ovc=True):
    """A tiny M3ED layout by hand: returns the arrays written, for hand-computed expectations."""
    rng = np.random.default_rng(0)
    t = np.sort(rng.integers(0, 1_000_000, n_events)).astype(np.int64)  # 1 s of events
    x = rng.integers(0, 64, n_events).astype(np.uint16)
    y = rng.integers(0, 48, n_events).astype(np.uint16)
    p = rng.integers(0, 2, n_events).astype(np.int8)
    ms = np.searchsorted(t, np.arange(0, 1001) * 1000).astype(np.uint64)
    T_left_lidar = make_T(np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0.0]]), [0.1, -0.2, 0.05])
    T_left_right = make_T(rot_z(0.01), [0.12, 0.0, 0.0])  # right-camera points -> left frame
    with h5py.File(root / f"{name}_data.h5", "w") as f:
        for cam, T in (("left", np.eye(4)), ("right", T_left_right)):
            g = f.create_group(f"prophesee/{cam}")
            for k, v in (("x", x), ("y", y), ("t", t), ("p", p), ("ms_map_idx", ms)):
                g.create_dataset(k, data=v, chunks=True, compression="lzf")
            c = g.create_group("calib")
            c["intrinsics"] = np.array([50.0, 51.0, 32.0, 24.0]) + (cam == "right")
            c["distortion_model"] = "radtan"
            c["distortion_coeffs"] = np.zeros(4)
            c["resolution"] = np.array([64, 48])
            c["T_to_prophesee_left"] = T
            c["camera_model"] = "pinhole"
        f["ouster/calib/T_to_prophesee_left"] = T_left_lidar
        if with_ovc:
            f["ovc/left/data"] = np.arange(5 * 8 * 12, dtype=np.uint8).reshape(5, 8, 12, 1)
            f["ovc/ts"] = np.array([0, 250_000, 500_000, 750_000, 1_000_000], np.int64)
    n_pose = 10
    ts = (np.arange(n_pose) * 100_000 + 50_000).astype(np.int64)
    Ln_T_L0 = np.stack([make_T(rot_z(0.05 * i), [-0.3 * i, 0.1, 0.0]) for i in range(n_pose)])
    with h5py.File(root / f"{name}_pose_gt.h5", "w") as f:
        f["ts"] = ts
        f["Ln_T_L0"] = Ln_T_L0
        f["Cn_T_C0"] = Ln_T_L0
        f["ts_map_prophesee_left"] = np.searchsorted(t, ts)
    pts = rng.uniform([-4, -8, -2], [14, 8, 2], (3000, 3)).astype(np.float32)
    write_pcd(root / f"{name}_global.pcd", pts)
    return dict(t=t, x=x, y=y, p=p, ts=ts, Ln_T_L0=Ln_T_L0, pts=pts,
                T_left_lidar=T_left_lidar, T_left_right=T_left_right)


KALIBR = """cam0:
  T_cam_imu:
  - [1.0, 0.0, 0.0, 0.1]
  - [0.0, 1.0, 0.0, 0.0]
  - [0.0, 0.0, 1.0, 0.0]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [-0.048, 0.011, -0.055, 0.0215]
  distortion_model: equidistant
  intrinsics: [226.38, 226.15, 173.64, 133.73]
  resolution: [346, 260]
  rostopic: /davis/left/image_raw
  T_cam0_lidar:
  - [0.0, -1.0, 0.0, 0.01]
  - [0.0, 0.0, -1.0, 0.02]
  - [1.0, 0.0, 0.0, 0.03]
  - [0.0, 0.0, 0.0, 1.0]   # trailing comment
cam1:
  intrinsics: [1, 2, 3, 4]
"""


def write_tiny_mvsec(root, name="fly"):
    """A tiny MVSEC layout by hand (events, 6 poses, 3 NaN-padded scans); returns the arrays."""
    rng = np.random.default_rng(3)
    t0 = 1_500_000_000.25
    n = 3000
    t = np.sort(rng.uniform(t0, t0 + 1.0, n))
    ev = np.stack([rng.integers(0, 346, n), rng.integers(0, 260, n), t,
                   rng.choice([-1.0, 1.0], n)], 1)
    ev[0, 2] = t0
    pose_ts = t0 + 0.2 + 0.1 * np.arange(6)
    T_world_cam = np.stack([make_T(rot_z(0.1 * k), [0.5 * k, 0, 0]) for k in range(6)])
    T_cam_lidar = make_T(np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0.0]]), [0, 0.05, 0])
    scans = np.full((3, 5, 4), np.nan, np.float32)
    scans[0, :3, :3] = [[2, 0, 0], [3, 1, 0], [4, -1, 0.5]]
    scans[2, :2, :3] = [[5, 0, 0], [6, 2, 0]]
    scans_ts = pose_ts[[0, 2, 4]] + 0.001
    with h5py.File(root / f"{name}_data.hdf5", "w") as f:
        f["davis/left/events"] = ev
        f["velodyne/scans"] = scans
        f["velodyne/scans_ts"] = scans_ts
    with h5py.File(root / f"{name}_gt.hdf5", "w") as f:
        f["davis/left/pose"] = T_world_cam
        f["davis/left/pose_ts"] = pose_ts
    return dict(t0=t0, ev=ev, pose_ts=pose_ts, T_world_cam=T_world_cam, T_cam_lidar=T_cam_lidar,
                scans=scans)


def data_config(root, **kw):
    """A DataConfig of the hand-written tiny M3ED files (``write_tiny_m3ed``) under ``root``."""
    from evloc_jax.data.config import DataConfig

    base = dict(root=str(root), train_sequences=("tiny",), test_sequence="tiny", margin=2,
                crop=(32, 48), representation="count")
    base.update(kw)
    return DataConfig(**base)


# a tiny simulated sequence with cached random event frames, its config, and a random network:
# shared by the evaluation and command-line tests
TINY_W, TINY_H, TINY_NAME = 64, 48, "tiny_eval"


@pytest.fixture(scope="session")
def tiny_set(tmp_path_factory):
    """A simulated sequence, cached random event frames, a config (TOML + object)."""
    from evloc_jax.config import load_config
    from evloc_jax.data import cache
    from evloc_jax.data.samples import SampleSource, perturbation_path
    from evloc_jax.data.synthetic import SimulationConfig, simulate_sequence

    root = tmp_path_factory.mktemp("eval")
    sim = SimulationConfig(width=TINY_W, height=TINY_H, duration=1.0, right_camera=False, grayscale=False)
    simulate_sequence(root / "data", TINY_NAME, sim, seed=3)
    rng = np.random.default_rng(0)
    for i in range(11):
        cache.save_atomic(cache.item_path(root / "cache", TINY_NAME, "left", "frames_tsts", i),
                          rng.random((TINY_H, TINY_W, 2)).astype(np.float32))
    data = {"root": str(root / "data"), "train_sequences": [TINY_NAME], "test_sequence": TINY_NAME,
            "margin": 2, "crop": [TINY_H, TINY_W], "cache_dir": str(root / "cache"),
            "test_perturbations": "", "batch_size": 1}
    path = write_toml(root / "tiny.toml", {"data": data, "model": MODEL, "localize": {"iters": 2},
                                           "eval": {"out_dir": str(root / "results")}})
    cfg = load_config(path)
    SampleSource(cfg.data, "test")  # generates the test perturbations (data.test_perturbations "")
    return {"root": root, "toml": path, "cfg": cfg, "data": data,
            "perturbations": str(perturbation_path(cfg.data))}


@pytest.fixture(scope="session")
def tiny_ckpt(tiny_set):
    path = tiny_set["root"] / "run"
    model, variables = random_checkpoint(tiny_set["cfg"], path)
    return path, model, variables
