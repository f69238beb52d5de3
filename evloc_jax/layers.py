"""The package's import graph, checked: ``python -m evloc_jax.layers`` prints it.

Every module belongs to a room: a subpackage (``geometry``, ``events``, ...) or a top-level
module (``config``, ``weights``, ...). Rooms sit on layers, and a room may import only rooms of
lower layers (and itself). The check reads every import statement of every module, the lazy
ones inside functions included, so an import that only runs on some path is checked too; it
also looks for cycles between modules. Exit status 1 on any violation.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGE = "evloc_jax"
ROOT = Path(__file__).resolve().parent
# lowest first; rooms on one layer do not import each other
LAYERS = (
    ("options", "errors"),  # plain-value records and the user-error types: import nothing of the project
    ("geometry", "events"),  # pure jnp
    ("models",),  # flax
    ("data",),
    ("training",),
    ("pose",),  # the method's pose steps and the one localisation pipeline
    ("evaluation",),
    ("tracking",),  # following a flight: the pipeline window after window, drawn with evaluation's plots
    ("config",),  # the experiment configuration: the sections of the rooms below
    ("weights",),  # checkpoints and release files -> (model, variables)
    ("commands",),
    ("cli",),
    ("__main__", "__init__", "layers"),  # entry points, and this check (imports nothing)
)


def layer_of() -> dict[str, int]:
    return {room: i for i, rooms in enumerate(LAYERS) for room in rooms}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" and len(parts) > 1 else parts)


def room_of(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _is_module(name: str) -> bool:
    path = ROOT.parent / Path(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def imports_of(path: Path, module: str) -> set[str]:
    """The project modules that ``path`` imports anywhere in its code."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == PACKAGE}
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this module's package
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != PACKAGE:
                continue
            # "from evloc_jax.data import cache" imports the module cache; a name that is not a
            # module comes from the target itself
            subs = {f"{target}.{a.name}" for a in node.names if _is_module(f"{target}.{a.name}")}
            found |= subs
            if len(subs) < len(node.names):
                found.add(target)
    return found - {module}


def graph() -> dict[str, set[str]]:
    """module -> the project modules it imports."""
    return {module_name(p): imports_of(p, module_name(p)) for p in sorted(ROOT.rglob("*.py"))}


def violations(edges: dict[str, set[str]]) -> list[str]:
    """Imports that go up or sideways, rooms that are on no layer, and module cycles."""
    layer = layer_of()
    out = []
    for module, targets in sorted(edges.items()):
        room = room_of(module)
        if room not in layer:
            out.append(f"{module}: room {room!r} is on no layer (add it to LAYERS)")
            continue
        for target in sorted(targets):
            other = room_of(target)
            if other == room or other == "__init__":
                continue
            if other not in layer:
                out.append(f"{module} imports {target}: room {other!r} is on no layer")
            elif layer[other] >= layer[room]:
                out.append(f"{module} (layer {layer[room]}, {room}) imports {target} (layer "
                           f"{layer[other]}, {other}): imports must go down")
    out += [f"import cycle: {' -> '.join(c)}" for c in cycles(edges)]
    return out


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected group of modules that import each other."""
    found, state, stack = [], {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for t in sorted(edges.get(m, ())):
            if t not in edges:
                continue
            if state.get(t) == "open":
                found.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = "done"

    for m in sorted(edges):
        if m not in state:
            visit(m)
    return found


def room_graph(edges: dict[str, set[str]]) -> dict[str, set[str]]:
    rooms: dict[str, set[str]] = {}
    for module, targets in edges.items():
        rooms.setdefault(room_of(module), set()).update(
            room_of(t) for t in targets if room_of(t) not in (room_of(module), "__init__"))
    return rooms


def main() -> int:
    edges = graph()
    rooms = room_graph(edges)
    layer = layer_of()
    print(f"{PACKAGE}: {len(edges)} modules, {sum(map(len, edges.values()))} imports between them")
    for i, names in reversed(list(enumerate(LAYERS))):
        for room in names:
            below = sorted(rooms.get(room, ()), key=lambda r: (-layer.get(r, -1), r))
            print(f"  {i:2d} {room:11s} -> {', '.join(below) if below else '(nothing of the project)'}")
    bad = violations(edges)
    for line in bad:
        print(f"VIOLATION {line}")
    print("imports only go down, no cycle" if not bad else f"{len(bad)} violation(s)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
