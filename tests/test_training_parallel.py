"""The sharded (data-parallel) step equals the single-device step, on 2 fake CPU devices."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import json
    import jax, numpy as np, optax
    from conftest import StandIn, synthetic_batches, tiny_config
    from evloc_jax.training import parallel
    from evloc_jax.training.state import create_train_state, seed_keys
    from evloc_jax.training.steps import eval_step_fn, select_batch, train_step_fn

    assert jax.device_count() == 2, jax.devices()
    cfg = tiny_config(data={"batch_size": 4})
    model = StandIn()
    batches = [select_batch(b) for b in synthetic_batches(3, batch_size=4)]
    keys = seed_keys(0)

    def run(sharded):
        # plain SGD: Adam's first steps (g / sqrt(g^2)) amplify float noise in tiny gradients
        state = create_train_state(model, cfg, keys["init"], train_rng=keys["train"],
                                   tx=optax.chain(optax.clip_by_global_norm(1.0), optax.sgd(0.05)))
        if sharded:
            mesh = parallel.make_mesh()
            state = parallel.replicate(state, mesh)
            step = parallel.jit_sharded(train_step_fn(model, cfg), mesh)
            ev = parallel.jit_sharded(eval_step_fn(model, cfg), mesh, donate=False, returns_state=False)
            put = lambda b: parallel.shard_batch(b, mesh)
        else:
            one = jax.devices()[0]
            state = jax.device_put(state, one)
            step = jax.jit(train_step_fn(model, cfg), donate_argnums=0)
            ev = jax.jit(eval_step_fn(model, cfg))
            put = lambda b: jax.device_put(b, one)
        losses = []
        for b in batches:
            batch = put(b)
            if sharded:
                assert len(batch["depth"].sharding.device_set) == 2
            state, m = step(state, batch)
            losses.append(float(m["loss"]))
        epe = float(ev(state, put(batches[0]))["epe"])
        return losses, jax.tree.map(np.asarray, state.params), epe

    l1, p1, e1 = run(False)
    l2, p2, e2 = run(True)
    diff = max(float(np.abs(a - b).max()) for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p2)))
    scale = max(float(np.abs(a).max()) for a in jax.tree.leaves(p1))
    print(json.dumps({"loss1": l1, "loss2": l2, "param_diff": diff, "scale": scale, "epe": [e1, e2]}))
""")


def test_sharded_step_equals_single_device_step():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]))
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    for a, b in zip(out["loss1"], out["loss2"]):
        assert abs(a - b) <= 1e-5 * max(1.0, abs(a)), out
    assert out["loss1"][0] != out["loss1"][-1]  # it trained
    assert out["param_diff"] <= 1e-5 * max(1.0, out["scale"]), out
    assert abs(out["epe"][0] - out["epe"][1]) <= 1e-5 * max(1.0, out["epe"][0])


def test_batch_that_does_not_split_is_refused():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]))
    code = textwrap.dedent("""
        import numpy as np
        from evloc_jax.data.pipeline import ArrayDataset, Loader
        from evloc_jax.training import parallel
        try:
            parallel.shard_batch({"depth": np.zeros((3, 4, 4, 1))}, parallel.make_mesh())
        except ValueError as err:
            print("REFUSED", err)
        try:  # before any step: the loader's batch against this process's devices
            parallel.check_share(Loader(ArrayDataset({"x": np.zeros((8, 1))}), 3))
        except ValueError as err:
            print("EARLY", err)
    """)
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)
    assert "REFUSED" in proc.stdout and "multiple of 2" in proc.stdout, proc.stdout + proc.stderr
    assert "EARLY train_iter: 3 samples per batch do not split over the 2 devices of this " \
           "process; make data.batch_size a multiple of 2" in proc.stdout, proc.stdout
