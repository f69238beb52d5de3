"""A deterministic, seeded, resumable input pipeline (grain-like, written for evloc-jax).

- Order: epoch ``e`` visits the samples in ``np.random.default_rng([seed, e]).permutation(n)``
  (or 0..n-1 without shuffling).
- Randomness of one sample (augmentation, training perturbation) comes from
  ``sample_rng(seed, epoch, index)``, so it does not depend on which worker reads it, or when.
- Batches have a fixed shape: with ``drop_remainder`` the last partial batch of an epoch is dropped;
  without it, it is padded by repeating samples of the epoch and ``batch["batch_valid"]`` is False there.
- Workers: threads or (spawned) processes; results are collected in submission order, so the
  batches do not depend on the number of workers or on scheduling.
- State: ``loader.state()`` is a JSON-able dict ``{"epoch", "position", "seed", "num_samples",
  "batch_size"}``; ``loader.restore(state)`` continues with exactly the batches that would have
  come next.
- Processes of a multi-process run (``process_index``, ``process_count``): ``batch_size`` is the
  global batch; every process reads only its share of each batch, the contiguous slice
  ``[i * b, (i + 1) * b)`` (``b = batch_size / process_count``) of the batch's global indices, from
  the same seeded order. The shares are disjoint, their union in process order is the batch of
  one process, and the state (a position in the global order) is the same on every process, so
  it resumes a run with any number of processes.

A source is any object with ``__len__()`` and ``get(index, rng) -> dict[str, np.ndarray]`` (every
sample with the same keys and shapes). Processes need a picklable source.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
from collections import deque
from typing import Any, Protocol

import numpy as np


class Source(Protocol):
    def __len__(self) -> int: ...

    def get(self, index: int, rng: np.random.Generator) -> dict[str, np.ndarray]: ...


def sample_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The numpy Generator of one sample in one epoch (independent of workers)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(epoch), int(index)]))


def epoch_order(seed: int, epoch: int, n: int, shuffle: bool = True) -> np.ndarray:
    """(n,) int64 sample order of an epoch."""
    if not shuffle:
        return np.arange(n, dtype=np.int64)
    return np.random.default_rng([int(seed), int(epoch)]).permutation(n).astype(np.int64)


class ArrayDataset:
    """A picklable in-memory source: ``arrays[k][index]``, plus ``noise`` drawn from the sample
    rng when ``noise`` is True (to test that per-sample randomness is reproducible)."""

    def __init__(self, arrays: dict[str, np.ndarray], noise: bool = False):
        self.arrays, self.noise = arrays, noise

    def __len__(self) -> int:
        return len(next(iter(self.arrays.values())))

    def get(self, index: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        out = {k: np.asarray(v[index]) for k, v in self.arrays.items()}
        if self.noise:
            out["noise"] = rng.standard_normal(3).astype(np.float32)
        return out


_WORKER_SOURCE: Any = None


def _init_worker(source) -> None:
    global _WORKER_SOURCE
    _WORKER_SOURCE = source


def _load(source, seed: int, epoch: int, index: int) -> dict[str, np.ndarray]:
    src = source if source is not None else _WORKER_SOURCE
    return src.get(int(index), sample_rng(seed, epoch, index))


def stack(samples: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack samples key by key into (B, ...) arrays; a shape mismatch is a ValueError."""
    out = {}
    for k in samples[0]:
        try:
            out[k] = np.stack([np.asarray(s[k]) for s in samples])
        except ValueError as err:
            shapes = sorted({np.shape(s[k]) for s in samples})
            raise ValueError(f"samples disagree on the shape of {k!r}: {shapes} ({err})") from None
    return out


class Loader:
    """Fixed-shape batches from a source in a seeded, resumable order (see module docstring).

    Args:
      source: ``__len__`` + ``get(index, rng)``.
      batch_size: samples per batch.
      seed: order and per-sample randomness.
      shuffle: permute per epoch (training) or keep 0..n-1 (evaluation).
      drop_remainder: drop the last partial batch (training) or pad it with ``batch_valid`` False.
      num_workers: 0 reads in this thread; >0 uses a pool of that size.
      worker: "thread" or "process" (spawned processes; the source is pickled once per worker).
      prefetch: batches read ahead.
      process_index, process_count: this process's share of every batch (module docstring);
        ``batch_size`` must divide by ``process_count``.
    """

    def __init__(self, source: Source, batch_size: int, *, seed: int = 0, shuffle: bool = True,
                 drop_remainder: bool = True, num_workers: int = 0, worker: str = "thread",
                 prefetch: int = 2, process_index: int = 0, process_count: int = 1):
        n = len(source)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if process_count < 1 or not 0 <= process_index < process_count:
            raise ValueError(f"process_index {process_index} of process_count {process_count}: "
                             "give 0 <= process_index < process_count")
        if batch_size % process_count:
            raise ValueError(f"the batch of {batch_size} samples does not split over "
                             f"{process_count} processes; make data.batch_size a multiple of "
                             f"{process_count}")
        if n == 0 or (drop_remainder and n < batch_size):
            raise ValueError(f"the source has {n} samples, fewer than one batch of {batch_size}; "
                             f"lower batch_size or set drop_remainder=False")
        if worker not in ("thread", "process"):
            raise ValueError(f"worker must be 'thread' or 'process', got {worker!r}")
        self.source, self.batch_size, self.seed = source, int(batch_size), int(seed)
        self.shuffle, self.drop_remainder = bool(shuffle), bool(drop_remainder)
        self.num_workers, self.worker, self.prefetch = int(num_workers), worker, max(int(prefetch), 1)
        self.num_samples = n
        self.process_index, self.process_count = int(process_index), int(process_count)
        self.local_batch_size = self.batch_size // self.process_count
        self.epoch, self.position = 0, 0
        self._pool = None
        self._pending: deque = deque()  # (epoch, position, futures)

    # -- order ------------------------------------------------------------------------------
    @property
    def steps_per_epoch(self) -> int:
        n, b = self.num_samples, self.batch_size
        return n // b if self.drop_remainder else -(-n // b)

    def batch_indices(self, epoch: int, position: int) -> tuple[np.ndarray, np.ndarray]:
        """(B,) sample indices and (B,) valid flags of batch ``position`` of ``epoch``."""
        order = epoch_order(self.seed, epoch, self.num_samples, self.shuffle)
        idx = np.arange(position * self.batch_size, (position + 1) * self.batch_size)
        valid = idx < self.num_samples
        return order[idx % self.num_samples], valid

    @property
    def process_share(self) -> tuple[int, int]:
        """(process_index, process_count): whose share of each batch this loader reads."""
        return self.process_index, self.process_count

    def local_indices(self, epoch: int, position: int) -> tuple[np.ndarray, np.ndarray]:
        """This process's (b,) sample indices and valid flags of batch ``position`` of ``epoch``:
        the slice ``[i * b, (i + 1) * b)`` of :meth:`batch_indices`."""
        idx, valid = self.batch_indices(epoch, position)
        lo = self.process_index * self.local_batch_size
        return idx[lo:lo + self.local_batch_size], valid[lo:lo + self.local_batch_size]

    # -- state ------------------------------------------------------------------------------
    def state(self) -> dict:
        """JSON-able position of the *next* batch."""
        return {"epoch": int(self.epoch), "position": int(self.position), "seed": self.seed,
                "num_samples": self.num_samples, "batch_size": self.batch_size}

    def restore(self, state: dict) -> None:
        """Continue from a saved :meth:`state`; the source, seed and batch size must match."""
        for k in ("seed", "num_samples", "batch_size"):
            if k in state and int(state[k]) != getattr(self, k):
                raise ValueError(f"pipeline state has {k}={state[k]}, this loader has "
                                 f"{getattr(self, k)}: it belongs to another configuration")
        self._drain()
        self.epoch, self.position = int(state["epoch"]), int(state["position"])

    # -- reading ----------------------------------------------------------------------------
    def _executor(self):
        if self._pool is None and self.num_workers > 0:
            if self.worker == "thread":
                self._pool = cf.ThreadPoolExecutor(self.num_workers)
            else:
                self._pool = cf.ProcessPoolExecutor(
                    self.num_workers, mp_context=mp.get_context("spawn"),
                    initializer=_init_worker, initargs=(self.source,))
        return self._pool

    def _submit(self, epoch: int, position: int):
        idx, valid = self.local_indices(epoch, position)
        pool = self._executor()
        src = self.source if self.worker == "thread" or pool is None else None
        if pool is None:
            futs = [_load(self.source, self.seed, epoch, i) for i in idx]
        else:
            futs = [pool.submit(_load, src, self.seed, epoch, int(i)) for i in idx]
        self._pending.append((epoch, position, idx, valid, futs))

    def _advance(self, epoch: int, position: int) -> tuple[int, int]:
        position += 1
        if position >= self.steps_per_epoch:
            return epoch + 1, 0
        return epoch, position

    def _drain(self) -> None:
        for *_, futs in self._pending:
            for f in futs:
                if isinstance(f, cf.Future):
                    f.cancel()
        self._pending.clear()

    def __iter__(self):
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        """The next batch (this process's share: B / process_count samples): the source's keys
        stacked to (b, ...), plus ``index`` (b,) int64 and ``batch_valid`` (b,) bool. Batches run
        on across epochs; see :meth:`epoch_batches`."""
        e, p = self.epoch, self.position
        ahead = self.prefetch if self.num_workers > 0 else 1  # inline: nothing to overlap
        while len(self._pending) < ahead:
            last = (self._pending[-1][0], self._pending[-1][1]) if self._pending else None
            ne, np_ = self._advance(*last) if last else (e, p)
            self._submit(ne, np_)
        pe, pp, idx, valid, futs = self._pending.popleft()
        assert (pe, pp) == (e, p), "pipeline prefetch out of step"
        samples = [f.result() if isinstance(f, cf.Future) else f for f in futs]
        batch = stack(samples)
        batch["index"] = idx
        batch["batch_valid"] = valid
        self.epoch, self.position = self._advance(e, p)
        return batch

    def epoch_batches(self):
        """The remaining batches of the current epoch."""
        e = self.epoch
        while self.epoch == e:
            yield next(self)

    def close(self) -> None:
        self._drain()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
