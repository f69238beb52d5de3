"""Two real processes (``jax.distributed`` on 127.0.0.1, CPU collectives) train like one.

Each process reads its own share of every global batch of 4 (``Loader(process_index=,
process_count=)``) and the mesh spans both processes' devices. After N steps the parameters
equal those of one process with the same global batch (to float tolerance: the reductions are
ordered otherwise); a two-process run stopped after k steps and resumed by two new processes
ends with the same parameters as the uninterrupted two-process run; only process 0 writes files
and prints.
"""

import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
N, K = 6, 4  # steps of the run (2 epochs of 3 steps), and where the split run stops (mid-epoch)

WORKER = textwrap.dedent("""
    import json, sys, warnings
    from pathlib import Path
    import jax, numpy as np
    from conftest import ListIterator, StandIn, synthetic_batches, tiny_config
    from evloc_jax.data.pipeline import ArrayDataset, Loader
    from evloc_jax.training import parallel
    from evloc_jax.training.loop import train_and_evaluate

    phase, out = sys.argv[1], Path(sys.argv[2])
    joined = parallel.initialize_distributed()
    pid, count = parallel.process_share()
    assert joined == (phase != "single") and count == (1 if phase == "single" else 2)
    assert jax.device_count() == count and jax.local_device_count() == 1

    # Adam's eps well above float noise: the conv bias before batch norm has a zero gradient up
    # to rounding, which eps 1e-8 would turn into lr-sized steps that differ with the
    # reduction order (1e-3 here against 3e-8)
    cfg = tiny_config(data={"batch_size": 4}, train={"epochs": 2, "schedule": "onecycle",
                                                     "warmup": 0.3, "eps": 1e-3})
    arrays = {k: np.concatenate([b[k] for b in synthetic_batches(3, batch_size=4)])
              for k in ("depth", "events", "flow", "mask")}  # 12 samples: 3 batches an epoch
    val = {k: v[:6] for k, v in arrays.items()}  # 2 validation batches, the last one padded

    def loader():
        return Loader(ArrayDataset(arrays), 4, seed=5, process_index=pid, process_count=count)

    def val_iter():
        with Loader(ArrayDataset(val), 4, shuffle=False, drop_remainder=False,
                    process_index=pid, process_count=count) as lo:
            yield from lo.epoch_batches()

    def run(name, **kw):
        state = train_and_evaluate(cfg, out / name, model=StandIn(), train_iter=kw.pop("it", loader()),
                                   val_iter=val_iter, progress=True,
                                   log=lambda line: print("LOG", line, flush=True), **kw)
        leaves = jax.tree.leaves({"params": state.params, "batch_stats": state.batch_stats,
                                  "opt_state": state.opt_state})
        np.savez(out / f"{name}-{pid}.npz", step=int(state.step), *[np.asarray(x) for x in leaves])

    if phase in ("single", "first"):
        run(phase if phase == "single" else "full")
    if phase == "first":
        try:  # an iterator that reads every sample of each batch on both processes is refused
            train_and_evaluate(cfg, out / "refused", model=StandIn(),
                               train_iter=ListIterator(synthetic_batches(2, batch_size=2)))
        except ValueError as err:
            print("REFUSED", err, flush=True)
        try:  # process 0 refuses a used run folder; the other process stops with its message
            train_and_evaluate(cfg, out / "full", model=StandIn(), train_iter=loader())
        except ValueError as err:
            print("USED", type(err).__name__, err, flush=True)
        try:  # a mesh whose rows do not follow the processes would mix the shares up
            mesh = jax.sharding.Mesh(np.asarray(jax.devices()[::-1]), ("data",))
            parallel.shard_batch({"depth": np.zeros((2, 4, 4, 1), np.float32)}, mesh)
        except ValueError as err:
            print("MESH", err, flush=True)
        run("split", max_steps=%(K)d)
    if phase == "resume":
        run("split", resume=True)
    print("DONE", pid, flush=True)
""" % {"K": K})


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(phase: str, out: Path, processes: int, timeout: float = 240.0) -> list[str]:
    """Run the worker in ``processes`` processes (2: one jax.distributed run); their outputs.
    Every process is killed when one fails or the time runs out."""
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]))
    for key in ("XLA_FLAGS", "JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        env.pop(key, None)
    if processes > 1:
        env.update(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{free_port()}",
                   JAX_NUM_PROCESSES=str(processes))
    procs, logs = [], []
    try:
        for i in range(processes):
            log = open(out / f"{phase}-{i}.log", "w+")  # noqa: SIM115 - closed below
            logs.append(log)
            procs.append(subprocess.Popen(
                [sys.executable, "-c", WORKER, phase, str(out)], cwd=ROOT, stdout=log,
                stderr=subprocess.STDOUT, env=dict(env, JAX_PROCESS_ID=str(i))))
        deadline = time.monotonic() + timeout
        while any(p.poll() is None for p in procs):
            if any(p.returncode not in (None, 0) for p in procs) or time.monotonic() > deadline:
                break
            time.sleep(0.2)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        texts = []
        for log in logs:
            log.seek(0)
            texts.append(log.read())
            log.close()
    for i, (p, text) in enumerate(zip(procs, texts)):
        assert p.returncode == 0, f"{phase}: process {i} exited {p.returncode}:\n{text[-4000:]}"
    return texts


def arrays(path: Path) -> tuple[int, list[np.ndarray]]:
    with np.load(path) as f:
        return int(f["step"]), [f[f"arr_{i}"] for i in range(len(f.files) - 1)]


def lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


def layout(folder: Path) -> list[str]:
    """The run's files and step folders, down to the items of each step."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                  if len(p.relative_to(folder).parts) <= 4)


@pytest.mark.slow
def test_two_processes_train_like_one_and_resume(tmp_path):
    single = launch("single", tmp_path, 1)
    first = launch("first", tmp_path, 2)
    for i in (0, 1):
        assert "REFUSED train_iter reads every sample of each batch, but this is process " \
               f"{i} of 2" in first[i], first[i][-3000:]
        assert f"MESH the mesh gives process {i} the batch rows" in first[i]
    used = f"{tmp_path / 'full'} already holds checkpoints (step 6)"
    assert f"USED UserError {used}" in first[0]
    assert f"USED PrimaryProcessUserError process 0 stopped the run: {used}" in first[1]

    step, one = arrays(tmp_path / "single-0.npz")
    _, full = arrays(tmp_path / "full-0.npz")
    _, full1 = arrays(tmp_path / "full-1.npz")
    assert step == N and len(one) == len(full) > 0
    for a, b in zip(full, full1):  # the parameters are replicated: the same on both processes
        np.testing.assert_array_equal(a, b)
    fresh_diff = max(float(np.abs(a - b).max()) for a, b in zip(one, full))
    scale = max(float(np.abs(a).max()) for a in one)
    assert fresh_diff <= 1e-5 * max(1.0, scale), (fresh_diff, scale)

    ref = lines(tmp_path / "single" / "metrics.jsonl")
    got = lines(tmp_path / "full" / "metrics.jsonl")  # written once, by process 0
    assert [(x["step"], x["split"]) for x in got] == [(x["step"], x["split"]) for x in ref]
    assert [x["step"] for x in got if x["split"] == "val"] == [3, 6]
    for a, b in zip(ref, got):
        assert b["loss" if a["split"] == "train" else "epe"] == pytest.approx(
            a["loss" if a["split"] == "train" else "epe"], rel=1e-4, abs=1e-5)
        if a["split"] == "val":
            assert b["valid"] == a["valid"]  # the padded validation samples count nowhere
    assert ref[0]["loss"] != ref[N - 1]["loss"]  # it trained
    # the same run folder as one process writes (steps kept, best step, their items)
    assert layout(tmp_path / "full") == layout(tmp_path / "single")
    assert "checkpoints/best/6/state" in layout(tmp_path / "full")
    assert not (tmp_path / "refused").exists()

    resumed = launch("resume", tmp_path, 2)
    assert "LOG resuming" in resumed[0] and "LOG resuming" not in resumed[1]
    assert "train:" in resumed[0] and "train:" not in resumed[1]  # the progress bar
    step, split = arrays(tmp_path / "split-0.npz")
    _, split1 = arrays(tmp_path / "split-1.npz")
    assert step == N
    for a, b, c in zip(full, split, split1):  # the resumed run ends where the full one did
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    assert lines(tmp_path / "split" / "metrics.jsonl") == got
