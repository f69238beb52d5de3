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
from test_training_support import StandIn, synthetic_batches, tiny_config

from evloc_jax.errors import ConfigMismatchError, MissingInputError, UserError, WriteError
from evloc_jax.training import checkpoint as ckpt_mod
from evloc_jax.training.checkpoint import (ArchitectureMismatchError, CheckpointFallbackWarning,
                                           Checkpointer, load_weights_info)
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
    with pytest.raises(ArchitectureMismatchError, match=r"params\.Conv_0\.kernel: checkpoint \(3, 3, 3, 8\) float32, model \(3, 3, 3, 4\)"):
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
