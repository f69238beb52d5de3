"""Running the cameras of a sequence: in threads of this process or in worker processes.

``simulate_cameras`` runs every camera's render loop (``render_loop.simulate_camera``) at once and
hands the batches to the writers on the calling thread in an order that does not depend on timing,
so the files are the same however the cameras ran. Worker processes (``camera_process``) avoid
the GIL contention of threads but cost a start-up; ``use_camera_processes`` picks by size.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable

from evloc_jax.data.synthetic import camera_process
from evloc_jax.data.synthetic.config import SimulationConfig
from evloc_jax.data.synthetic.render_loop import simulate_camera
from evloc_jax.data.synthetic.world import World

# Below this much work (sub-samples x seconds) a camera process's start-up (~3 s: importing JAX,
# compiling its own ray caster) costs more than the GIL contention of threads saves.
PROCESS_MIN_WORK = 1.0e6


def use_camera_processes(config: SimulationConfig, n_cams: int) -> bool:
    """The default of ``simulate_cameras(processes=None)``: one process per camera when there are
    several and the sequence is big enough (``PROCESS_MIN_WORK``), else threads."""
    work = config.width * config.height * config.supersample ** 2 * config.duration
    return n_cams > 1 and work >= PROCESS_MIN_WORK


def simulate_cameras(world: World, config: SimulationConfig, cams: list, sinks: list[Callable],
                     progress: Callable[[float], None] | None = None,
                     processes: bool | None = None) -> list[dict]:
    """Simulate several cameras (cams: [(T_off, rng)]) at once and feed each camera's batches to
    its sink ``sinks[i](batch, t_us)`` on the calling thread in an order that does not depend on
    timing: the pending batch with the smallest end time goes first (ties: the lower camera
    index). So the same seed writes byte-identical files however the cameras are run:
    ``processes`` True: one Python process per camera (``camera_process``; no shared GIL),
    False: one thread per camera (the ray caster releases the GIL, the numpy around it does not),
    None: ``use_camera_processes``. Returns each camera's render statistics (``simulate_camera``);
    an exception in a camera is raised here, and the other cameras are stopped."""
    if len(cams) == 1:
        return [simulate_camera(world, config, cams[0][0], cams[0][1], sinks[0], progress)]
    if processes is None:
        processes = use_camera_processes(config, len(cams))
    stop = threading.Event()
    queues = [queue.Queue(maxsize=4) for _ in cams]
    procs: list = []

    def work(i: int) -> None:
        def put(item):
            while not stop.is_set():
                try:
                    queues[i].put(item, timeout=0.1)
                    return
                except queue.Full:
                    pass
            raise RuntimeError("simulation cancelled")

        try:
            if processes:
                for msg in camera_process.messages(procs[i]):
                    put(msg)
            else:
                T_off, rng = cams[i]
                stats = simulate_camera(world, config, T_off, rng, lambda b, t: put(("batch", b, t)))
                put(("done", stats, None))
        except BaseException as e:  # handed to the caller
            if not stop.is_set():
                put(("error", e, None))

    threads = [threading.Thread(target=work, args=(i,), daemon=True) for i in range(len(cams))]
    head: list = [None] * len(cams)
    stats: list = [None] * len(cams)
    last_t = [0] * len(cams)
    try:
        if processes:
            for T_off, rng in cams:
                procs.append(camera_process.start(world, config, T_off, rng))
        for th in threads:
            th.start()
        while any(st is None for st in stats):
            for i, q in enumerate(queues):
                while head[i] is None and stats[i] is None:
                    kind, a, b = q.get()
                    if kind == "error":
                        raise a
                    if kind == "done":
                        stats[i] = a
                    else:
                        head[i] = (a, b)
            ready = [i for i in range(len(cams)) if head[i] is not None]
            if not ready:
                continue
            i = min(ready, key=lambda j: (head[j][1], j))
            batch, t_us = head[i]
            head[i] = None
            sinks[i](batch, t_us)
            if progress is not None:
                progress((t_us - last_t[i]) * 1e-6)
            last_t[i] = t_us
    finally:
        stop.set()
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
        for th in threads:
            if th.is_alive():
                th.join()
        for proc in procs:
            proc.wait()
            proc.stdout.close()
    return stats
