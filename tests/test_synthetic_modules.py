"""The simulator package's layout: no import cycles, a worker process that needs only the render
loop, and a package import that stays light."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import evloc_jax.data.synthetic as synthetic

PKG = "evloc_jax.data.synthetic"
ROOT = Path(synthetic.__file__).parent


def import_graph(folder: Path, pkg: str) -> dict[str, set[str]]:
    """module -> the package modules it imports anywhere in its source (function bodies too)."""
    mods = {p.stem for p in folder.glob("*.py")}
    graph: dict[str, set[str]] = {}
    for m in mods:
        deps = set()
        for node in ast.walk(ast.parse((folder / f"{m}.py").read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            for n in names:
                if n.startswith(pkg + ".") and n[len(pkg) + 1:].split(".")[0] in mods:
                    deps.add(n[len(pkg) + 1:].split(".")[0])
        graph[m] = deps - {m}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a list of modules (first = last), or None."""
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(m):
        state[m] = 1
        path.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                return path[path.index(d):] + [d]
            if d not in state and (c := visit(d)):
                return c
        state[m] = 2
        path.pop()
        return None

    for m in sorted(graph):
        if m not in state and (c := visit(m)):
            return c
    return None


def test_cycle_finder_finds_a_cycle(tmp_path):
    (tmp_path / "a.py").write_text(f"def f():\n    from {PKG}.b import g\n")
    (tmp_path / "b.py").write_text(f"from {PKG} import c\n")
    (tmp_path / "c.py").write_text(f"import {PKG}.a\n")
    (tmp_path / "d.py").write_text(f"from {PKG}.c import x\n")
    graph = import_graph(tmp_path, PKG)
    assert graph == {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"c"}}
    assert find_cycle(graph) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "d": {"a", "b"}}) is None


def test_no_import_cycles_and_one_job_per_module():
    graph = import_graph(ROOT, PKG)
    assert find_cycle(graph) is None, find_cycle(graph)
    assert "simulate" not in graph and "command" not in graph  # evloc simulate: commands/simulate.py
    assert graph["camera_process"] == {"render_loop"}  # the worker never imports the scheduling
    assert graph["render_loop"] >= {"world"} and not graph["render_loop"] & {"schedule", "sequence", "writer"}
    assert graph["schedule"] >= {"camera_process", "render_loop"} and "sequence" not in graph["schedule"]
    assert not graph["world"] & {"render_loop", "schedule", "sequence", "writer", "render"}


def _modules_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys; print(' '.join(sorted(sys.modules)))"],
                         capture_output=True, text=True, check=True).stdout
    return set(out.split())


def test_worker_entry_point_loads_only_the_render_loop():
    loaded = _modules_after(f"import {PKG}.camera_process, {PKG}.render_loop")
    assert f"{PKG}.render_loop" in loaded and f"{PKG}.world" in loaded
    assert not {f"{PKG}.{m}" for m in ("schedule", "sequence", "writer")} & loaded


def test_package_import_is_light_and_the_api_loads_on_use():
    assert "numpy" not in _modules_after(f"import {PKG}, {PKG}.presets")  # evloc --help imports presets
    from evloc_jax.data.synthetic import SequencePaths, build_world, simulate_sequence
    from evloc_jax.data.synthetic.sequence import SequencePaths as P
    from evloc_jax.data.synthetic.sequence import simulate_sequence as s
    from evloc_jax.data.synthetic.world import build_world as b

    assert (SequencePaths, simulate_sequence, build_world) == (P, s, b)
    assert set(synthetic.__all__) <= set(dir(synthetic))
