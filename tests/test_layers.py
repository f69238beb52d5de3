"""The import graph (evloc_jax.layers): imports only go down, no cycle; and the check itself
catches an upward import, a sideways one, a room on no layer and a cycle."""

from __future__ import annotations

import subprocess
import sys

from conftest import REPO_ROOT
from evloc_jax import layers


def test_the_package_imports_only_go_down():
    """``python -m evloc_jax.layers`` as it is run by hand, in a process of its own: CPython 3.11
    counts the AST builder's recursion once per interpreter, so a parse in another thread of the
    pytest process (an import in a checkpoint writer's thread) can fail this one's with "AST
    constructor recursion depth mismatch" (python/cpython#106905)."""
    res = subprocess.run([sys.executable, "-m", "evloc_jax.layers"], cwd=REPO_ROOT, text=True,
                         capture_output=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "imports only go down, no cycle" in res.stdout and " pose " in res.stdout


def test_the_check_finds_upward_sideways_unknown_and_cyclic_imports():
    edges = {
        "evloc_jax.geometry.depth": {"evloc_jax.pose.pnp"},  # up
        "evloc_jax.events.tsts": {"evloc_jax.geometry.depth"},  # sideways (same layer)
        "evloc_jax.pose.pnp": {"evloc_jax.geometry.depth", "evloc_jax.pose.errors"},  # fine
        "evloc_jax.pose.errors": {"evloc_jax.pose.pnp"},  # a cycle inside the room
        "evloc_jax.gadgets.x": set(),  # on no layer
    }
    found = layers.violations(edges)
    assert any("geometry.depth (layer 1, geometry) imports evloc_jax.pose.pnp" in v for v in found)
    assert any("events.tsts (layer 1, events) imports evloc_jax.geometry.depth" in v for v in found)
    assert any("'gadgets' is on no layer" in v for v in found)
    assert any(v.startswith("import cycle:") and "pose.errors" in v for v in found)
    assert not any(v.startswith("evloc_jax.pose.pnp (") for v in found)  # pose -> geometry is down


def test_lazy_and_relative_imports_are_read(tmp_path, monkeypatch):
    pkg = tmp_path / "evloc_jax"
    (pkg / "data").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "data" / "__init__.py").write_text("")
    (pkg / "data" / "cache.py").write_text("")
    (pkg / "training").mkdir()
    (pkg / "training" / "__init__.py").write_text("")
    (pkg / "training" / "loop.py").write_text("")
    (pkg / "data" / "reader.py").write_text(
        "from . import cache\n\ndef f():\n    from evloc_jax.training import loop\n")
    monkeypatch.setattr(layers, "ROOT", pkg)
    assert layers.imports_of(pkg / "data" / "reader.py", "evloc_jax.data.reader") == {
        "evloc_jax.data.cache", "evloc_jax.training.loop"}
