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
        run("split", max_steps=K)
    if phase == "resume":
        run("split", resume=True)
    print("DONE", pid, flush=True)
""").replace("max_steps=K", f"max_steps={K}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def spawn(tag: str, out: Path, processes: int, argv: list[str], *, stop_on_failure: bool,
          timeout: float = 240.0) -> list[tuple[int, str]]:
    """``python argv`` in ``processes`` processes (2: one jax.distributed run on 127.0.0.1):
    (exit status, output) of each. Every process still running is killed when the time runs out
    (or, with ``stop_on_failure``, when one fails)."""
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
            log = open(out / f"{tag}-{i}.log", "w+")  # noqa: SIM115 - closed below
            logs.append(log)
            procs.append(subprocess.Popen([sys.executable, *argv], cwd=ROOT, stdout=log,
                                          stderr=subprocess.STDOUT,
                                          env=dict(env, JAX_PROCESS_ID=str(i))))
        deadline = time.monotonic() + timeout
        while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
            if stop_on_failure and any(p.returncode not in (None, 0) for p in procs):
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
    return [(p.returncode, text) for p, text in zip(procs, texts)]


def launch(phase: str, out: Path, processes: int) -> list[str]:
    """The worker's ``phase`` in ``processes`` processes, which must all succeed; their outputs."""
    runs = spawn(phase, out, processes, ["-c", WORKER, phase, str(out)], stop_on_failure=True)
    for i, (rc, text) in enumerate(runs):
        assert rc == 0, f"{phase}: process {i} exited {rc}:\n{text[-4000:]}"
    return [text for _, text in runs]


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
    launch("single", tmp_path, 1)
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
        # the same supervised pixels: each sample once per batch (a share read twice would
        # leave the means as they are but double this count), the padding of the last
        # validation batch nowhere
        assert b["valid"] == a["valid"]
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


@pytest.mark.slow
def test_evloc_train_under_two_processes_stops_each_with_one_line(tmp_path):
    """``evloc train`` started twice with JAX_COORDINATOR_ADDRESS/JAX_NUM_PROCESSES/JAX_PROCESS_ID:
    a batch that does not split over the processes, and a run folder already used, stop both
    processes with status 2 and one error line each (the second one found by process 0)."""
    from evloc_jax.data.synthetic import simulate_sequence
    from evloc_jax.data.synthetic.config import SimulationConfig

    sim = SimulationConfig(width=96, height=64, duration=0.8, right_camera=False, grayscale=True)
    for i in (0, 1):
        simulate_sequence(tmp_path / "data", f"synthetic_{i}", sim, seed=i)
    used = tmp_path / "run"
    used.mkdir()
    (used / "config.json").write_text("{}")
    cli = ["-m", "evloc_jax", "train", "--config", str(ROOT / "configs" / "synthetic_tiny.toml"),
           "--set", f'data.root="{tmp_path / "data"}"', "--set", "data.margin=1",
           "--set", "data.representation=grayscale", "--workdir", str(used), "--no-progress"]

    odd = spawn("odd", tmp_path, 2, cli + ["--set", "data.batch_size=3"], stop_on_failure=False)
    for rc, text in odd:
        assert rc == 2, text[-3000:]
        assert "evloc train: error: the batch of 3 samples does not split over 2 processes; " \
               "make data.batch_size a multiple of 2" in text, text[-3000:]

    (rc0, text0), (rc1, text1) = spawn("used", tmp_path, 2, cli, stop_on_failure=False)
    line = f"{used} already holds a run; resume it (--resume) or choose another workdir"
    assert rc0 == 2 and f"evloc train: error: {line}" in text0, text0[-3000:]
    assert rc1 == 2 and f"evloc train: error: process 0 stopped the run: {line}" in text1, \
        text1[-3000:]
    assert [x for x in text0.splitlines() + text1.splitlines() if "evloc train" in x] == \
        [f"evloc train: error: {line}", f"evloc train: error: process 0 stopped the run: {line}"]
    assert (used / "config.json").read_text() == "{}"  # nothing written
