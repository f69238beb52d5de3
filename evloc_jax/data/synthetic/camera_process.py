"""One camera of a sequence simulated in a Python process of its own, for ``schedule.simulate_cameras``.

Why: a camera spends about a third of its time in Python (the bisection's numpy, event
generation, jit dispatch). Two camera threads of one process wait for each other's GIL, and the
cores then idle; in two processes the 10 s 320 x 240 default sequence takes ~10 % less wall time
(docs/synthetic.md, "Cost"). The code and the Generator state are the same as in a thread, so the
events, and the files, are byte-identical.

Protocol: the parent writes one pickle ``(world, config, T_off, rng)`` to the child's stdin; the
child writes a stream of pickles to its stdout: ``("batch", EventBatch, t_us)`` for each coarse
interval, then ``("done", stats, None)`` or ``("error", exception, traceback text)``. The child's
own prints (and C-level output) go to stderr, so they cannot corrupt the stream. The child runs
as ``python -m evloc_jax.data.synthetic.camera_process`` and imports only the render loop
(``render_loop.simulate_camera``), never the scheduling or the writing.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import traceback
from collections.abc import Iterator
from pathlib import Path

_PROTOCOL = pickle.HIGHEST_PROTOCOL


def start(world, config, T_off, rng) -> subprocess.Popen:
    """Start a camera process and hand it its task; read its output with ``messages``."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[3])  # the folder holding evloc_jax/, whatever sys.path was
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.Popen([sys.executable, "-m", "evloc_jax.data.synthetic.camera_process"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
    try:
        pickle.dump((world, config, T_off, rng), proc.stdin, protocol=_PROTOCOL)
        proc.stdin.close()
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    return proc


def messages(proc: subprocess.Popen) -> Iterator[tuple]:
    """The process's messages, up to and including its "done"; a camera's exception is raised
    here (with the child's traceback as a note), as is a child that dies without a word."""
    while True:
        try:
            kind, a, b = pickle.load(proc.stdout)
        except EOFError:
            code = proc.wait()
            raise RuntimeError(f"the camera process (pid {proc.pid}) exited with code {code} before it "
                               "finished; its own error, if it printed one, is above") from None
        if kind == "error":
            a.add_note(f"raised in the camera process (pid {proc.pid}):\n{b}")
            raise a
        yield kind, a, b
        if kind == "done":
            return


def _main() -> None:
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # anything else written to fd 1 (prints, C libraries) lands on stderr
    sys.stdout = sys.stderr
    world, config, T_off, rng = pickle.load(sys.stdin.buffer)
    from evloc_jax.data.synthetic.render_loop import simulate_camera

    def sink(batch, t_us) -> None:
        pickle.dump(("batch", batch, t_us), out, protocol=_PROTOCOL)
        out.flush()

    try:
        msg = ("done", simulate_camera(world, config, T_off, rng, sink), None)
    except BaseException as e:  # noqa: BLE001 - everything goes back to the parent
        tb = traceback.format_exc()
        try:
            pickle.dumps(e)
        except Exception:  # noqa: BLE001 - an exception that does not pickle goes back as text
            e = RuntimeError(repr(e))
        msg = ("error", e, tb)
    try:
        pickle.dump(msg, out, protocol=_PROTOCOL)
        out.flush()
    except BrokenPipeError:  # the parent stopped listening (it was cancelled)
        pass


if __name__ == "__main__":
    _main()
