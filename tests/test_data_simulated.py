"""The readers and samples on a sequence written by the simulator (``data.synthetic``)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from conftest import data_config
from evloc_jax.data.m3ed import M3EDSequence
from evloc_jax.data.pcd import read_pcd

pytestmark = pytest.mark.slow  # the simulation takes ~10-25 s on the shared CPU


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    from evloc_jax.data import synthetic as sim
    from evloc_jax.data.synthetic.config import SimulationConfig

    root = tmp_path_factory.mktemp("sim")
    # small and coarse (renders no finer than 2 ms) so that the test stays in seconds
    cfg = SimulationConfig(width=64, height=48, duration=1.0, supersample=1, max_log_step=4.0,
                           min_render_dt_us=2000, max_render_dt_us=20000)
    sim.simulate_sequence(root, "sim", cfg, seed=0)
    return root


def test_simulated_sequence_reads_as_m3ed(sim_root):
    seq = M3EDSequence(sim_root, "sim")
    with h5py.File(sim_root / "sim_data.h5") as f, h5py.File(sim_root / "sim_pose_gt.h5") as g:
        t = f["prophesee/left/t"][:]
        x = f["prophesee/left/x"][:]
        ts = g["ts"][:]
        L = g["Ln_T_L0"][:]
        T_left_lidar = f["ouster/calib/T_to_prophesee_left"][:]
        T_left_right = f["prophesee/right/calib/T_to_prophesee_left"][:]
        intr = f["prophesee/left/calib/intrinsics"][:]
    assert seq.num_poses == len(ts) >= 8
    np.testing.assert_array_equal(seq.calib("left").intrinsics, intr)
    P = read_pcd(sim_root / "sim_global.pcd").astype(np.float64)
    for i in (2, len(ts) - 1):
        w = seq.event_window(i)
        sel = (t > ts[i] - 100_000) & (t <= ts[i])  # whole-stream reference
        assert sel.sum() > 0
        np.testing.assert_array_equal(w.t, t[sel])
        np.testing.assert_array_equal(w.x, x[sel])
        PL = P @ L[i][:3, :3].T + L[i][:3, 3]
        keep = (PL[:, 0] > -1) & (PL[:, 0] < 10) & (PL[:, 1] > -5) & (PL[:, 1] < 5)
        left = PL[keep] @ T_left_lidar[:3, :3].T + T_left_lidar[:3, 3]
        np.testing.assert_allclose(seq.local_map(i), left, atol=1e-4)
        Tr = np.linalg.inv(T_left_right)
        np.testing.assert_allclose(seq.local_map(i, "right"), left @ Tr[:3, :3].T + Tr[:3, 3],
                                   atol=1e-4)


def test_simulated_samples(sim_root):
    from types import SimpleNamespace

    from evloc_jax.data.samples import SampleSource

    cfg = data_config(sim_root, train_sequences=("sim",), test_sequence="sim", representation="ts",
               crop=(40, 56), margin=1)
    test = SampleSource(cfg, "test")
    s = test.sample(0)
    assert s["view_ok"] and not s["events_empty"] and 0 < s["events"].max() <= 1.0
    assert (s["depth"] > 0).mean() > 0.1 and s["mask"].sum() > 10
    # unperturbed: the target flow is zero and the mask empty
    zero = SampleSource(SimpleNamespace(**{**vars(cfg), "max_trans": 0.0, "max_rot_deg": 0.0,
                                           "augment": False}), "train")
    z = zero.sample(0)
    assert z["view_ok"] and not z["mask"].any() and not z["flow"].any()
