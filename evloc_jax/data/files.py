"""Writing output files: atomically, with the mode the user's umask allows.

Every file the project writes (cache items, settings, perturbation CSVs, config.json, point
clouds, reports) goes through this module, so that:

- a file appears complete or not at all: it is written to a hidden temporary file in the same
  folder and renamed over the final name (``os.replace``, atomic on one file system); on any
  error, an interrupt or a full disk included, the temporary file is removed and an existing
  file of that name is left as it was;
- its mode is ``0o666 & ~umask`` (0644 with the usual umask 022), as ``open()`` would give;
  ``tempfile.mkstemp`` alone creates 0600, which a colleague on the same machine cannot read;
- a failed write is one ``errors.WriteError`` line naming the file (an OSError too, with its
  errno), e.g. a full disk: "writing X failed: No space left on device; nothing was written".

The guarantee covers a crash of the process (an error, a kill); surviving a power cut would also
need an fsync, which this module leaves out (it would slow the cache's thousands of files).

    with atomic_path("out/frame.png", suffix=".png") as tmp:   # any writer that takes a path
        fig.savefig(tmp)
    with atomic_open("out/table.csv", "w", newline="") as f:   # a file object
        f.write(text)
    write_text(path, text); write_bytes(path, data); write_json(path, obj); save_npy(path, a)
"""

from __future__ import annotations

import contextlib
import errno
import glob
import io
import json
import os
import re
import tempfile
import threading
from pathlib import Path

import numpy as np

from evloc_jax.errors import WriteError, is_disk_full

_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process's umask, read without changing it where the system allows (Linux /proc)."""
    try:
        m = re.search(r"^Umask:\s*([0-7]+)", Path("/proc/self/status").read_text(), re.M)
        if m:
            return int(m.group(1), 8)
    except OSError:
        pass
    with _UMASK_LOCK:  # elsewhere: set and restore (a file created meanwhile by another thread
        old = os.umask(0o077)  # gets the strict 077, never a looser mode)
        os.umask(old)
    return old


def file_mode() -> int:
    """Mode of a new regular file: 0o666 without the umask's bits (0644 for umask 022)."""
    return 0o666 & ~current_umask()


def _no_space(folder: Path) -> bool:
    """True when the file system of ``folder`` is (nearly) full: a writer that reports a short
    write without an errno (numpy's tofile does) failed for that."""
    try:
        st = os.statvfs(folder)
    except OSError:
        return False
    return st.f_bavail * st.f_frsize < (1 << 20)


def _fail(path: Path, err: BaseException) -> WriteError:
    full = is_disk_full(err) or (getattr(err, "errno", None) is None and _no_space(path.parent))
    reason = "No space left on device" if full else \
        (getattr(err, "strerror", None) or str(err) or type(err).__name__)
    hint = "free some space and run it again" if full else "fix that and run it again"
    return WriteError(f"writing {path} failed: {reason}; nothing was written ({hint})",
                      errno.ENOSPC if full else getattr(err, "errno", None))


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str = ""):
    """Yield a temporary path beside ``path``; when the block ends without error, the file there
    gets the umask's mode and is renamed to ``path``. On any error it is removed; an OSError
    becomes a ``WriteError`` naming ``path``. ``suffix`` ends the temporary name (for writers
    that pick a format from it, e.g. ``.png`` or ``.npy``). Parent folders are created."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp" + suffix)
    except OSError as err:
        raise _fail(path, err) from None
    tmp = Path(name)

    def strays():  # files a writer made by appending to the name (np.save adds ".npy")
        return list(tmp.parent.glob(glob.escape(tmp.name) + "?*"))

    def remove():
        for p in [tmp, *strays()]:
            p.unlink(missing_ok=True)

    try:
        try:
            os.fchmod(fd, file_mode())
        finally:
            os.close(fd)
        yield tmp
        if strays():
            raise ValueError(f"atomic_path({path}): the writer wrote {strays()[0].name} instead of "
                             f"the path it was given; pass suffix= with the ending it adds")
        os.replace(tmp, path)
    except OSError as err:
        remove()
        if isinstance(err, WriteError):
            raise
        raise _fail(path, err) from None
    except BaseException:
        remove()
        raise


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **kwargs):
    """``open(tmp, mode, **kwargs)`` on the temporary file of :func:`atomic_path`; the file is
    closed and renamed to ``path`` when the block ends without error."""
    if not mode.startswith("w"):
        raise ValueError(f"atomic_open: mode must start with 'w', got {mode!r}")
    with atomic_path(path) as tmp, open(tmp, mode, **kwargs) as f:
        yield f


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path, "wb") as f:
        f.write(data)


def write_text(path: str | os.PathLike, text: str, *, newline: str | None = None) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_open(path, "w", encoding="utf-8", newline=newline) as f:
        f.write(text)


def write_json(path: str | os.PathLike, obj, **dump_kwargs) -> None:
    """``json.dump(obj)`` to ``path`` atomically (the text is made first: an object that is not
    JSON raises before anything is created)."""
    write_text(path, json.dumps(obj, **dump_kwargs))


def save_npy(path: str | os.PathLike, array) -> None:
    """``np.save`` of ``array`` to ``path`` atomically (``path`` is used as given, no ``.npy``
    appended)."""
    array = np.asarray(array)
    buffer = io.BytesIO()  # whole in memory first: a short write is then an ordinary OSError
    np.save(buffer, array, allow_pickle=False)
    write_bytes(path, buffer.getbuffer())


def append_line(path: str | os.PathLike, line: str) -> None:
    """Append one line (a newline is added) to a log file in a single write; the file gets the
    umask's mode like any ``open()``. A failed write is a ``WriteError`` naming the file (a line
    cut short by a kill is the log reader's to skip: see ``read_jsonl``)."""
    path = Path(path)
    try:
        with path.open("a", encoding="utf-8") as f:
            f.write(line.rstrip("\n") + "\n")
    except OSError as err:
        raise _fail(path, err) from None


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """The records of a JSON-lines log; a last line cut short (a kill during an append) is
    skipped, a damaged line elsewhere is a ValueError naming the line."""
    path = Path(path)
    if not path.exists():
        return []
    text = path.read_text(encoding="utf-8")
    lines = text.split("\n")
    out = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except ValueError:
            if i == len(lines) - 1:  # no newline after it: the unfinished last line
                break
            raise ValueError(f"{path}: line {i + 1} is not JSON; the log is damaged") from None
    return out
