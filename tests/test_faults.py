"""Fault injection: every bad input or fault gets its one-line error or its recovery, and nothing
is lost (docs/training.md "Resume", docs/events.md "The event gate", docs/data.md "Errors").

Training faults compare against an uninterrupted reference run of the same config: a run that is
killed (in-process: the save interrupted at chosen points with KeyboardInterrupt, the cleanup
that a real kill never runs switched off; and once with a real SIGKILL of a subprocess), or
whose checkpoints are damaged, must resume to bit-identical parameters, optimiser state,
metrics log and best checkpoint.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest

from conftest import StandIn, synthetic_batches, tiny_config
from evloc_jax.errors import ConfigMismatchError, MissingInputError, UserError, WriteError
from evloc_jax.training import checkpoint as ckpt_mod
from evloc_jax.training.checkpoint import (
    ArchitectureMismatchError,
    Checkpointer,
    CheckpointFallbackWarning,
    load_weights_info,
)
from evloc_jax.training.loop import train_and_evaluate
from evloc_jax.training.state import create_train_state

TESTS = Path(__file__).resolve().parent

# ------------------------------------------------------------------ training: the reference run
CFG = tiny_config(train={"epochs": 3, "schedule": "onecycle", "warmup": 0.3, "keep": 2})
N = 3  # steps per epoch: 6 samples, 2 per batch; checkpoints at steps 3, 6, 9


def batches():
    return synthetic_batches(3)


def loader():
    from evloc_jax.data.pipeline import ArrayDataset, Loader

    b = batches()
    arrays = {k: np.concatenate([x[k] for x in b]) for k in b[0]}
    return Loader(ArrayDataset(arrays), batch_size=2, seed=0, shuffle=True)


def val_batches():
    """Validation on the training batches: the EPE falls, so best/ is written at 3, 6 and 9."""
    return iter(batches())


def train(workdir, **kw):
    return train_and_evaluate(kw.pop("cfg", CFG), workdir, model=kw.pop("model", StandIn()),
                              train_iter=loader(), val_iter=val_batches, progress=False, **kw)


def same(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb))


def template():
    return create_train_state(StandIn(), CFG, jax.random.PRNGKey(0))


def log_records(workdir):
    return [json.loads(x) for x in (Path(workdir) / "metrics.jsonl").read_text().splitlines()]


def best_of(workdir):
    """(step, state) of the run's best checkpoint."""
    state, extra = Checkpointer(Path(workdir) / "checkpoints").restore(template(), which="best")
    return int(state.step), state


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("reference")
    state = train(root / "run")
    return {"dir": root / "run", "state": state, "log": log_records(root / "run"),
            "best": best_of(root / "run")}


def assert_same_run(workdir, state, reference):
    """The resumed run ends where the uninterrupted one did: parameters, optimiser state and
    batch statistics bit for bit, the same metrics log and the same best checkpoint."""
    ref = reference["state"]
    assert int(state.step) == int(ref.step) == 3 * N
    assert same(state.params, ref.params), "parameters differ from the uninterrupted run"
    assert same(state.opt_state, ref.opt_state) and same(state.batch_stats, ref.batch_stats)
    assert log_records(workdir) == reference["log"]
    step, best = best_of(workdir)
    assert step == reference["best"][0] and same(best.params, reference["best"][1].params)
    leftovers = [p for p in Path(workdir, "checkpoints").rglob("*")
                 if ckpt_mod.TMP_SUFFIX in p.name or p.name.startswith(ckpt_mod.DELETING)]
    assert not leftovers


class Kill(KeyboardInterrupt):
    """What a Ctrl-C or a kill does to the save (a KeyboardInterrupt: no except Exception stops it)."""


@pytest.fixture
def kill_at(monkeypatch):
    """``kill_at(point, n)``: the n-th call at ``point`` raises Kill, as a kill would stop the
    process there, and the cleanup that only a live process runs is switched off."""
    from orbax.checkpoint._src.path import atomicity

    calls = {"n": 0}

    def arm(point, n):
        if point == "rename":  # everything written, the temporary folder not renamed yet
            owner, name = atomicity, "on_commit_callback"
        elif point == "extra":  # the arrays written, the JSON item not
            owner, name = ckpt_mod.ocp.JsonCheckpointHandler, "async_save"
        elif point == "delete":  # an old step renamed out of the way, not yet removed
            owner, name = ckpt_mod.shutil, "rmtree"
        elif point == "before-latest":  # best/<step> complete, latest/<step> not begun
            owner, name = Checkpointer, "save"
        else:
            raise ValueError(point)
        original = getattr(owner, name)

        def hit(*args, **kwargs):
            if point == "delete" and not str(args[0]).split("/")[-1].startswith(ckpt_mod.DELETING):
                return original(*args, **kwargs)
            calls["n"] += 1
            if calls["n"] == n:
                raise Kill(f"killed at {point} #{n}")
            return original(*args, **kwargs)

        monkeypatch.setattr(owner, name, hit)
        monkeypatch.setattr(Checkpointer, "_remove_partial", lambda self, final: None)
        return calls

    return arm


@pytest.mark.parametrize("point,n", [
    ("rename", 2),          # the issue's case: first latest save killed, best/3 complete
    ("before-latest", 1),   # between best/3 and latest/3
    ("rename", 1),          # inside the first best save
    ("extra", 3),           # inside best/6, arrays written, extra not
    ("rename", 4),          # inside latest/6
    ("delete", 1),          # removing the old best step after best/6
])
def test_kill_inside_the_save_resumes_to_identical_parameters(tmp_path, reference, kill_at,
                                                             monkeypatch, point, n):
    calls = kill_at(point, n)
    with pytest.raises(Kill):
        train(tmp_path / "run")
    assert calls["n"] == n
    monkeypatch.undo()
    state = train(tmp_path / "run", resume=True)
    assert_same_run(tmp_path / "run", state, reference)


def test_first_save_killed_leaves_what_the_issue_saw_and_resumes(tmp_path, reference, kill_at,
                                                                monkeypatch):
    """``latest/3.orbax-checkpoint-tmp`` left, ``best/3`` complete: resume continues at step 3
    from best/ (before: restarted at step 1 and failed at step 3, 'already exists')."""
    kill_at("rename", 2)
    with pytest.raises(Kill):
        train(tmp_path / "run")
    ck = tmp_path / "run" / "checkpoints"
    assert list((ck / "latest").glob("3" + ckpt_mod.TMP_SUFFIX + "*")) and (ck / "best" / "3").is_dir()
    monkeypatch.undo()
    lines = []
    state = train(tmp_path / "run", resume=True, log=lines.append)
    assert lines == [f"resuming {tmp_path / 'run'} from {ck / 'best' / '3'} (step 3)"]
    assert_same_run(tmp_path / "run", state, reference)


KILLED_RUN = """
import os, sys, time
sys.path.insert(0, {tests!r})
import test_faults as tf
from orbax.checkpoint._src.path import atomicity
original, calls = atomicity.on_commit_callback, []

async def slow(*args, **kwargs):  # the 4th save (latest/6) stops just before its rename
    calls.append(1)
    if len(calls) == 4:
        open({marker!r}, "w").close()
        time.sleep(120)
    return await original(*args, **kwargs)

atomicity.on_commit_callback = slow
tf.train({workdir!r})
"""


def test_sigkill_inside_the_save_resumes_to_identical_parameters(tmp_path, reference):
    """A real SIGKILL while orbax holds latest/6 under its temporary name."""
    marker, workdir = tmp_path / "inside-the-save", tmp_path / "run"
    script = KILLED_RUN.format(tests=str(TESTS), marker=str(marker), workdir=str(workdir))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 240
        while not marker.exists():
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "the subprocess never reached the save"
            time.sleep(0.2)
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()
    assert list((workdir / "checkpoints" / "latest").glob("6" + ckpt_mod.TMP_SUFFIX + "*"))
    state = train(workdir, resume=True)
    assert_same_run(workdir, state, reference)


def damage(step_dir: Path) -> None:
    """Garble every array file of a step (names kept)."""
    files = [p for p in (step_dir / "state").rglob("*") if p.is_file()]
    assert files
    for p in files:
        p.write_bytes(b"\x00garbage" * 7)


def test_damaged_newest_step_resumes_to_identical_parameters(tmp_path, reference):
    """latest/6 and best/6 damaged: falls back to step 3, says so, retrains 4..6 and saves step 6
    again (before: 'Checkpoint for step 6 already exists', the retrained steps lost)."""
    run = tmp_path / "run"
    train(run, max_steps=2 * N)
    ck = run / "checkpoints"
    damage(ck / "latest" / "6")
    damage(ck / "best" / "6")
    with pytest.warns(CheckpointFallbackWarning) as caught:
        state = train(run, resume=True)
    text = " | ".join(str(w.message) for w in caught)
    assert "latest/6 is damaged" in text and "best/6 is damaged" in text
    assert f"resuming from {ck / 'latest' / '3'} (step 3)" in text
    assert sorted(p.name for p in (ck / "damaged").iterdir()) == ["best-6", "latest-6"]
    assert_same_run(run, state, reference)


def test_damaged_best_is_written_again_from_latest(tmp_path, reference):
    run = tmp_path / "run"
    train(run, max_steps=2 * N)
    damage(run / "checkpoints" / "best" / "6")
    with pytest.warns(CheckpointFallbackWarning, match="best checkpoint of step 6 written again"):
        state = train(run, resume=True)
    assert (run / "checkpoints" / "damaged" / "best-6").is_dir()  # set aside, not deleted
    assert_same_run(run, state, reference)


def test_every_checkpoint_damaged_starts_again_and_ends_the_same(tmp_path, reference):
    run = tmp_path / "run"
    train(run, max_steps=N)
    damage(run / "checkpoints" / "latest" / "3")
    damage(run / "checkpoints" / "best" / "3")
    with pytest.warns(CheckpointFallbackWarning, match="starting again from step 0"):
        state = train(run, resume=True)
    assert_same_run(run, state, reference)


def test_log_line_cut_by_a_kill_is_dropped_on_resume(tmp_path, reference):
    run = tmp_path / "run"
    train(run, max_steps=N)
    with (run / "metrics.jsonl").open("a") as f:
        f.write('{"step": 4, "split": "tr')  # what a kill during an append leaves
    state = train(run, resume=True)
    assert_same_run(run, state, reference)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # orbax's threads
def test_disk_full_during_a_save_is_one_line_and_leaves_nothing_half_written(
        tmp_path, reference, monkeypatch):
    run, calls = tmp_path / "run", {"n": 0}
    original = ckpt_mod.ocp.JsonCheckpointHandler.async_save

    async def full(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:  # latest/6
            raise OSError(errno.ENOSPC, "No space left on device")
        return await original(self, *args, **kwargs)

    monkeypatch.setattr(ckpt_mod.ocp.JsonCheckpointHandler, "async_save", full)
    with pytest.raises(WriteError) as err:
        train(run)
    msg = str(err.value)
    assert "\n" not in msg and "No space left on device" in msg and "latest/6" in msg
    assert "--resume" in msg and err.value.errno == errno.ENOSPC
    assert isinstance(err.value, UserError) and isinstance(err.value, OSError)
    ck = run / "checkpoints"
    assert sorted(os.listdir(ck / "latest")) == ["3"]  # nothing of step 6 left
    monkeypatch.undo()
    state = train(run, resume=True)
    assert_same_run(run, state, reference)


def test_resume_with_another_config_is_refused_with_the_keys_and_changes_nothing(tmp_path):
    run = tmp_path / "run"
    train(run, max_steps=N)
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    other = tiny_config(train={"epochs": 3, "schedule": "onecycle", "warmup": 0.3, "keep": 2},
                        model={"dropout": 0.5}, data={"crop": [16, 32]})
    with pytest.raises(ConfigMismatchError) as err:
        train(run, cfg=other, resume=True)
    msg = str(err.value)
    assert "\n" not in msg and "model.dropout" in msg and "data.crop" in msg
    assert "train.lr" not in msg  # only what differs
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
    allowed = tiny_config(train={"epochs": 3, "schedule": "onecycle", "warmup": 0.3, "keep": 2,
                                 "log_every": 3})
    assert int(train(run, cfg=allowed, resume=True).step) == 3 * N  # allowed changes resume


def test_checkpoint_of_another_architecture_is_refused_not_skipped(tmp_path):
    """Same config, a model whose arrays differ (before: called 'unreadable', restarted at step 1)."""
    run = tmp_path / "run"
    train(run, max_steps=N)
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    shapes = r"params\.Conv_0\.kernel: checkpoint \(3, 3, 3, 8\) float32, model \(3, 3, 3, 4\)"
    with pytest.raises(ArchitectureMismatchError, match=shapes):
        train(run, model=StandIn(features=4), resume=True)
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before


def test_resume_without_a_run_is_refused(tmp_path):
    with pytest.raises(MissingInputError, match="does not exist"):
        train(tmp_path / "nowhere", resume=True)
    assert not (tmp_path / "nowhere").exists()
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("x")
    with pytest.raises(MissingInputError, match="holds no training run"):
        train(tmp_path / "empty", resume=True)
    assert sorted(os.listdir(tmp_path / "empty")) == ["notes.txt"]
    assert isinstance(MissingInputError("x"), FileNotFoundError)


def test_a_folder_holding_a_run_is_refused_without_resume(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")  # a run killed before its first checkpoint
    with pytest.raises(UserError, match="already holds a run.*--resume"):
        train(run)


def test_load_weights_names_the_step_it_fell_back_to(tmp_path):
    run = tmp_path / "run"
    train(run, max_steps=2 * N)
    ck = run / "checkpoints"
    damage(ck / "best" / "6")
    shapes = template()
    with pytest.warns(CheckpointFallbackWarning, match=r"best/6 is unreadable.*using .*latest/6 \(step 6\)"):
        info = load_weights_info(ck, shapes.params, shapes.batch_stats)
    assert info.path == ck / "latest" / "6" and info.step == 6 and len(info.skipped) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        clean = load_weights_info(ck / "latest", shapes.params, shapes.batch_stats)
    assert clean.path == ck / "latest" / "6" and clean.skipped == ()
    assert same(info.params, clean.params)


def test_evaluation_refuses_a_checkpoint_lacking_modules(tmp_path):
    run = tmp_path / "run"
    train(run, max_steps=N)
    shapes = template()
    bigger = {**shapes.params, "offset_head": {"kernel": np.zeros((3, 2), np.float32)}}
    with pytest.raises(ArchitectureMismatchError, match="offset_head"):
        load_weights_info(run / "checkpoints", bigger, shapes.batch_stats, allow_fresh=False)


# ------------------------------------------------------------------ events: the one gate
import h5py  # noqa: E402

from conftest import (  # noqa: E402
    data_config,  # noqa: E402
    write_tiny_m3ed,
    write_tiny_mvsec,
)
from evloc_jax.data import cache, files  # noqa: E402
from evloc_jax.data.m3ed import M3EDSequence  # noqa: E402
from evloc_jax.data.preprocess import preprocess  # noqa: E402
from evloc_jax.errors import BadDataError  # noqa: E402
from evloc_jax.events import EventError  # noqa: E402


def rewrite(path, key, fn):
    """Replace dataset ``key`` of HDF5 file ``path`` with ``fn(old values)``."""
    with h5py.File(path, "r+") as f:
        data = fn(f[key][()])
        del f[key]
        f[key] = data


def swap_in_window(t, lo=260_000, hi=340_000):
    """Two events of the window of pose 3 (250..350 ms) out of order."""
    t = t.copy()
    i = int(np.searchsorted(t, lo))
    assert t[i + 1] <= hi
    t[i], t[i + 1] = t[i + 1] + 1, t[i]
    return t


def set_in_window(value):
    def fn(a, t=None):
        a = a.astype(np.float64 if isinstance(value, float) else a.dtype).copy()
        a[FIRST_IN_WINDOW] = value
        return a
    return fn


FIRST_IN_WINDOW = 1400  # an event of pose 3's window in the tiny file (checked below)

M3ED_CASES = {
    "unsorted timestamps": ("t", swap_in_window, ["/prophesee/left/t", "not sorted", "1 step"]),
    "x outside the sensor": ("x", set_in_window(64), ["/prophesee/left/x", "outside the sensor",
                                                       "x=64"]),
    "negative y": ("y", lambda a: set_in_window(-1)(a.astype(np.int32)),
                   ["/prophesee/left/y", "outside the sensor", "y=-1"]),
    "NaN x": ("x", set_in_window(float("nan")), ["/prophesee/left/x", "non-finite"]),
    "polarity 2": ("p", set_in_window(2), ["/prophesee/left/p", "polarity"]),
    "ms_map_idx past the arrays": ("ms_map_idx", lambda a: np.where(np.arange(len(a)) >= 300,
                                                                    a + 10_000, a).astype(a.dtype),
                                   ["/prophesee/left/ms_map_idx", "points outside the 5000 events"]),
    "ms_map_idx not matching t": ("ms_map_idx", lambda a: np.where(np.arange(len(a)) >= 240,
                                                                   a + 40, a).astype(a.dtype),
                                  ["/prophesee/left/ms_map_idx does not match", "rebuild"]),
    "ms_map_idx going back": ("ms_map_idx", lambda a: np.where(np.arange(len(a)) == 300, 0,
                                                               a).astype(a.dtype),
                              ["/prophesee/left/ms_map_idx goes back at [300]"]),
    "x shorter than t": ("x", lambda a: a[:-5], ["differ in shape", "/prophesee/left/x (4995,)"]),
}


@pytest.fixture
def tiny_m3ed(tmp_path):
    root = tmp_path / "data"
    root.mkdir()
    d = write_tiny_m3ed(root)
    assert 250_000 < d["t"][FIRST_IN_WINDOW] <= 350_000  # inside pose 3's window
    return root, d


@pytest.mark.parametrize("case", sorted(M3ED_CASES))
def test_bad_m3ed_events_are_one_line_naming_file_and_key(tiny_m3ed, case):
    root, _ = tiny_m3ed
    key, fn, words = M3ED_CASES[case]
    rewrite(root / "tiny_data.h5", f"prophesee/left/{key}", fn)
    seq = M3EDSequence(root, "tiny")
    with pytest.raises(BadDataError) as err:
        seq.event_window(3, "left")  # what SampleSource reads
    msg = str(err.value)
    assert "\n" not in msg and str(root / "tiny_data.h5") in msg, msg
    for word in words:
        assert word in msg, msg
    with pytest.raises(BadDataError):  # localize --h5 reads through events_between
        seq.events_between(250_000, 350_000, "left")
    seq.event_window(3, "right")  # the other camera's arrays are untouched: no error


def test_unsorted_hdf5_gives_an_error_and_never_a_frame(tiny_m3ed, tmp_path):
    """preprocess on the unsorted file: BadDataError, exit code 2 from the command; no frame of the
    bad window is ever cached (before: a wrong frame, exit 0)."""
    root, _ = tiny_m3ed
    rewrite(root / "tiny_data.h5", "prophesee/left/t", swap_in_window)
    cfg = data_config(root, cache_dir=str(tmp_path / "cache"), train_cameras=("left",), margin=2)
    with pytest.raises(BadDataError, match=r"tiny_data\.h5: timestamps /prophesee/left/t are not sorted"):
        preprocess(cfg, chunk=1, progress=False)
    frames = cache.item_path(cfg.cache_dir, "tiny", "left", "frames_count", 3).parent
    assert sorted(p.name for p in frames.iterdir()) == ["000002.npy"]  # the window before only
    from evloc_jax.data.samples import SampleSource

    with pytest.raises(BadDataError, match="not sorted"):
        SampleSource(data_config(root), "train").get(1, np.random.default_rng(0))  # pose 3, no cache


def test_bad_pose_file_is_named(tiny_m3ed):
    root, _ = tiny_m3ed
    rewrite(root / "tiny_pose_gt.h5", "Ln_T_L0", lambda a: np.where(np.arange(len(a))[:, None, None] == 4,
                                                                    np.nan, a))
    with pytest.raises(BadDataError, match=r"tiny_pose_gt\.h5: Ln_T_L0 is not finite at pose 4"):
        M3EDSequence(root, "tiny")


MVSEC_CASES = {
    "unsorted t": (lambda ev: ev[[*range(1000), 1001, 1000, *range(1002, len(ev))]],
                   ["/davis/left/events[:, 2] (t)", "not sorted"]),
    "NaN x": (lambda ev: _set(ev, 1000, 0, np.nan), ["/davis/left/events[:, 0] (x)", "non-finite"]),
    "x outside": (lambda ev: _set(ev, 1000, 0, 346.0), ["outside the sensor", "x=346"]),
    "fractional y": (lambda ev: _set(ev, 1000, 1, 3.5), ["/davis/left/events[:, 1] (y)",
                                                          "non-integer"]),
    "polarity 0": (lambda ev: _set(ev, 1000, 3, 0.0), ["/davis/left/events[:, 3] (p)",
                                                        "other than -1 or +1"]),
}


def _set(ev, i, j, v):
    ev = ev.copy()
    ev[i, j] = v
    return ev


@pytest.mark.parametrize("case", sorted(MVSEC_CASES))
def test_bad_mvsec_events_are_named(tmp_path, case):
    from evloc_jax.data.mvsec import MVSECSequence

    d = write_tiny_mvsec(tmp_path)
    fn, words = MVSEC_CASES[case]
    rewrite(tmp_path / "fly_data.hdf5", "davis/left/events", fn)
    t_event = d["ev"][1000, 2]
    k = int(np.argmin(np.abs(d["pose_ts"] - (t_event + 0.05))))
    assert d["pose_ts"][k] - 0.1 < t_event <= d["pose_ts"][k]  # the bad event is in window k
    seq = MVSECSequence(tmp_path / "fly_data.hdf5", tmp_path / "fly_gt.hdf5")
    with pytest.raises(BadDataError) as err:
        seq.event_window(k)
    msg = str(err.value)
    assert "\n" not in msg and "fly_data.hdf5" in msg
    for word in words:
        assert word in msg, msg


REPRESENTATIONS = ["event_count", "time_surface", "tsts", "voxel_grid", "silc"]
BAD_EVENTS = {
    "x = -1": (lambda x, y, t, p: (_put(x, -1), y, t, p), "outside the sensor"),
    "x = width": (lambda x, y, t, p: (_put(x, 24), y, t, p), "outside the sensor"),
    "NaN x": (lambda x, y, t, p: (_put(x.astype(float), np.nan), y, t, p), "non-finite"),
    "unsorted t": (lambda x, y, t, p: (x, y, t[::-1].copy(), p), "not sorted"),
    "polarity 3": (lambda x, y, t, p: (x, y, t, _put(p, 3)), "polarity"),
}


def _put(a, v):
    a = a.copy()
    a[5] = v
    return a


def _events(n=40, h=16, w=24):
    rng = np.random.default_rng(1)
    return (rng.integers(0, w, n), rng.integers(0, h, n),
            np.sort(rng.integers(0, 50_000, n)).astype(np.int64), rng.integers(0, 2, n))


@pytest.mark.parametrize("name", REPRESENTATIONS)
@pytest.mark.parametrize("case", sorted(BAD_EVENTS))
def test_representations_refuse_bad_events(name, case):
    """(before: x = -1 or NaN was written into another pixel, exit 0)."""
    import evloc_jax.events as ev

    fn = getattr(ev, name)
    x, y, t, p = _events()
    frame = np.asarray(fn(x, y, t, p, height=16, width=24))  # the good window works
    assert frame.shape[:2] == (16, 24)
    broken, words = BAD_EVENTS[case]
    with pytest.raises(EventError, match=words) as err:
        fn(*broken(x, y, t, p), height=16, width=24)
    assert f"{name}:" in str(err.value) and "index 5" in str(err.value) or case == "unsorted t"
    assert isinstance(err.value, ValueError)


def test_padding_is_not_checked_and_the_device_form_is_checked_too():
    import evloc_jax.events as ev

    x, y, t, p = _events()
    pw = ev.pad_events(x, y, t, p, 64)
    ev.tsts(pw.x, pw.y, pw.t, pw.p, height=16, width=24, valid=pw.valid, t_origin=pw.t_origin)
    bad_padding = pw._replace(x=np.where(pw.valid, pw.x, 999))  # padding is ignored
    ev.event_count(bad_padding.x, pw.y, pw.t, pw.p, height=16, width=24, valid=pw.valid)
    with pytest.raises(EventError, match="outside the sensor"):
        ev.event_count(np.where(pw.valid, 999, pw.x), pw.y, pw.t, pw.p, height=16, width=24,
                       valid=pw.valid)
    with pytest.raises(EventError, match="t_origin"):
        ev.time_surface(pw.x, pw.y, pw.t, pw.p, height=16, width=24, valid=pw.valid,
                        t_origin=float("nan"))


def test_pipeline_gate_runs_before_the_jitted_representation():
    from evloc_jax.data.samples import event_frames
    from evloc_jax.data.types import EventWindow

    x, y, t, p = _events()
    good = EventWindow(x, y, t, p, 0, 50_000)
    assert event_frames([good], "count", 16, 24).shape == (1, 16, 24, 2)
    with pytest.raises(BadDataError, match="event window 1 .*outside the sensor"):
        event_frames([good, good._replace(x=_put(x, -1))], "count", 16, 24)


# ------------------------------------------------------------------ the cache and preprocess
def test_bad_cache_items_are_named(tmp_path):
    ok = np.zeros((16, 24, 2), np.float32)
    cases = {
        "wrong shape": (np.zeros((16, 20, 2), np.float32), r"holds a \(16, 20, 2\) frame"),
        "NaN": (np.where(np.arange(2) == 0, np.nan, ok).astype(np.float32), "non-finite"),
        "not normalised": (ok + 3, "outside a normalised frame"),
        "integers": (ok.astype(np.int32), "not a normalised float frame"),
    }
    cache.load_frame(_saved(tmp_path / "ok.npy", ok), (16, 24, 2))
    for name, (array, words) in cases.items():
        path = _saved(tmp_path / f"{name}.npy", array)
        with pytest.raises(BadDataError, match=words) as err:
            cache.load_frame(path, (16, 24, 2))
        assert str(path) in str(err.value) and "evloc preprocess" in str(err.value)
    (tmp_path / "cut.npy").write_bytes(_saved(tmp_path / "x.npy", ok).read_bytes()[:100])
    with pytest.raises(BadDataError, match="damaged"):
        cache.load_frame(tmp_path / "cut.npy", (16, 24, 2))
    with pytest.raises(BadDataError, match="non-finite points"):
        cache.load_points(_saved(tmp_path / "m.npy", np.array([[0, 0, np.nan]], np.float32)))


def _saved(path, array):
    np.save(path, array)
    return path


def _listing(folder):
    return sorted(str(p.relative_to(folder)) for p in Path(folder).rglob("*"))


def test_preprocess_refuses_bad_arguments_before_writing(tiny_m3ed, tmp_path):
    root, _ = tiny_m3ed
    cfg = data_config(root, cache_dir=str(tmp_path / "cache"), train_cameras=("left",), margin=2)
    for chunk in (-3, 0, 2.5):
        with pytest.raises(UserError, match=rf"--chunk {chunk}: .*positive integer"):
            preprocess(cfg, chunk=chunk, progress=False)
    assert not (tmp_path / "cache").exists()  # (before: --chunk -3 did nothing, exit 0)
    preprocess(cfg, chunk=4, map_dtype="float16", progress=False)
    before = _listing(tmp_path / "cache")
    with pytest.raises(ConfigMismatchError, match=r"--map-dtype float32: .* holds float16 local maps"):
        preprocess(cfg, chunk=4, map_dtype="float32", progress=False)
    assert _listing(tmp_path / "cache") == before
    settings = tmp_path / "cache" / cache.SETTINGS_FILE
    settings.write_text(json.dumps({k: v for k, v in json.loads(settings.read_text()).items()
                                    if k != "map_dtype"}))  # a cache from before the record
    with pytest.raises(ConfigMismatchError, match=r"holds float16 local maps \(.*local_map"):
        preprocess(cfg, chunk=4, map_dtype="float32", progress=False)
    assert preprocess(cfg, chunk=4, progress=False)["skipped"] == 6  # None: the cache's dtype


# ------------------------------------------------------------------ output files
@pytest.fixture
def umask():
    old = os.umask(0o022)
    yield lambda m: os.umask(m)
    os.umask(old)


def _mode(path):
    return Path(path).stat().st_mode & 0o777


@pytest.mark.parametrize("mask,mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_every_writer_honours_the_umask(tmp_path, umask, mask, mode, tiny_m3ed):
    from evloc_jax.data.pcd import write_pcd
    from evloc_jax.data.splits import write_perturbations
    from evloc_jax.models import release

    umask(mask)
    root, _ = tiny_m3ed
    out = tmp_path / "out"
    written = []
    files.write_text(out / "a.txt", "x")
    files.write_json(out / "a.json", {"a": 1})
    files.write_bytes(out / "a.bin", b"x")
    files.save_npy(out / "a.npy", np.zeros(3))
    with files.atomic_path(out / "a.png", suffix=".png") as tmp:
        tmp.write_bytes(b"png")
    write_perturbations(out / "p.csv", np.zeros((2, 6)))
    write_pcd(out / "m.pcd", np.zeros((4, 3)))
    release.write_state_dict(out / "w.pth", {"a": np.zeros(2, np.float32)})
    written += sorted(out.iterdir())
    cfg = data_config(root, cache_dir=str(tmp_path / "cache"), train_cameras=("left",), margin=2)
    preprocess(cfg, chunk=4, progress=False)
    written += [p for p in (tmp_path / "cache").rglob("*") if p.is_file()]
    from evloc_jax.data.samples import SampleSource

    SampleSource(cfg, "test")  # generates the perturbation CSV
    written += list((tmp_path / "cache").glob("*.csv"))
    assert len(written) > 20
    assert {str(p): oct(_mode(p)) for p in written} == {str(p): oct(mode) for p in written}
    assert not [p for p in tmp_path.rglob(".*")]  # no temporary file left


def test_training_outputs_honour_the_umask(tmp_path, umask):
    umask(0o022)
    train(tmp_path / "run", max_steps=N)
    for name in ("config.json", "metrics.jsonl"):
        assert _mode(tmp_path / "run" / name) == 0o644, name
    ck = [p for p in (tmp_path / "run" / "checkpoints").rglob("*") if p.is_file()]
    assert ck and all(_mode(p) == 0o644 for p in ck)


@pytest.mark.parametrize("fault", [OSError(errno.ENOSPC, "No space left on device"),
                                   KeyboardInterrupt()])
def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, fault):
    path = tmp_path / "item.npy"
    cache.save_atomic(path, np.arange(3))
    expected = WriteError if isinstance(fault, OSError) else KeyboardInterrupt
    with pytest.raises(expected) as err:  # any writer given the temporary path ...
        with files.atomic_path(path, suffix=".npy") as tmp:
            np.save(tmp, np.arange(500))  # ... writes part of the file, then the fault
            raise fault
    if expected is WriteError:
        assert str(err.value) == (f"writing {path} failed: No space left on device; nothing was "
                                  "written (free some space and run it again)")
    with pytest.raises(expected):  # the same through a file object
        with files.atomic_open(path, "wb") as f:
            f.write(b"partial")
            raise fault
    with pytest.raises(expected):  # a writer that appends to the name it was given
        with files.atomic_path(path) as tmp:
            np.save(tmp, np.arange(500))  # writes <tmp>.npy
            raise fault
    with pytest.raises(ValueError, match="pass suffix="):  # the same, no fault: refused
        with files.atomic_path(path) as tmp:
            np.save(tmp, np.arange(500))
    np.testing.assert_array_equal(np.load(path), np.arange(3))
    assert sorted(os.listdir(tmp_path)) == ["item.npy"]


def test_disk_full_during_preprocess_then_resume_gives_the_full_cache(tiny_m3ed, tmp_path,
                                                                     monkeypatch):
    root, _ = tiny_m3ed
    ref_cfg = data_config(root, cache_dir=str(tmp_path / "ref"), train_cameras=("left",), margin=2)
    preprocess(ref_cfg, chunk=4, progress=False)
    cfg = data_config(root, cache_dir=str(tmp_path / "cache"), train_cameras=("left",), margin=2)
    real, calls = files.save_npy, {"n": 0}

    def full(path, array):
        calls["n"] += 1
        if calls["n"] == 5:
            with files.atomic_open(path, "wb") as f:
                f.write(b"\x93NUMPY")
                raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, array)

    monkeypatch.setattr(files, "save_npy", full)
    with pytest.raises(WriteError, match="No space left on device") as err:
        preprocess(cfg, chunk=4, progress=False)
    assert "\n" not in str(err.value)
    monkeypatch.undo()
    assert not [p for p in (tmp_path / "cache").rglob(".*")]  # no temporary file
    preprocess(cfg, chunk=4, progress=False)  # resumes
    assert _listing(tmp_path / "cache") == _listing(tmp_path / "ref")
    for p in (tmp_path / "ref").rglob("*.npy"):
        np.testing.assert_array_equal(np.load(p), np.load(tmp_path / "cache" / p.relative_to(tmp_path / "ref")))


@pytest.fixture
def small_disk(tmp_path):
    """A 160 KiB tmpfs (needs root, as CI has): a real full disk."""
    mount = tmp_path / "disk"
    mount.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=160k", "tmpfs", str(mount)],
                         capture_output=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", str(mount)], check=True)


def test_a_really_full_disk_is_one_line_and_leaves_complete_files(tiny_m3ed, small_disk):
    root, _ = tiny_m3ed
    cfg = data_config(root, cache_dir=str(small_disk / "cache"), margin=2)  # 12 frames of 24 KiB
    with pytest.raises(WriteError, match="No space left on device") as err:
        preprocess(cfg, chunk=4, progress=False)
    assert "\n" not in str(err.value) and err.value.errno == errno.ENOSPC
    assert not [p for p in small_disk.rglob(".*")]
    items = list(small_disk.rglob("*.npy"))
    assert items
    for p in items:  # every file there is complete
        cache.load(p)
