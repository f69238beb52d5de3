"""Error types for bad input that the user can fix (the bottom layer: imports nothing).

``UserError`` is a ``ValueError`` whose message is one line naming the file, key, setting or
argument at fault and what to do about it; a command-line front end prints it as that one line
(no traceback) and exits with status 2. The subclasses say what kind of thing was wrong, so a
caller can catch one kind; each is still a ``UserError`` (and a ``ValueError``).
"""

from __future__ import annotations

import errno as _errno


class UserError(ValueError):
    """Bad input, a bad setting or a bad state on disk, described in one line with its fix."""


class MissingInputError(UserError, FileNotFoundError):
    """A file or folder that the command needs does not exist (also a FileNotFoundError)."""


class BadDataError(UserError):
    """A data file's content is wrong: unsorted event times, pixels outside the sensor, NaN,
    an index map pointing past its arrays. The message names the file and the key."""


class ConfigMismatchError(UserError):
    """Settings differ from those a run, a checkpoint or a cache was made with (keys named)."""


class WriteError(UserError, OSError):
    """Writing an output failed (disk full, no permission); nothing half-written was left.
    Also an OSError, with the ``errno`` of the failure."""

    def __init__(self, message: str, errno: int | None = None):
        super().__init__(message)
        self.errno = errno


def is_disk_full(err: BaseException) -> bool:
    """True when ``err`` or an exception it was raised from is a disk-full / quota error
    (ENOSPC, EDQUOT), whether as an OSError or only in the text of a wrapped error."""
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, OSError) and err.errno in (_errno.ENOSPC, _errno.EDQUOT):
            return True
        text = str(err)
        if "No space left on device" in text or "Disk quota exceeded" in text:
            return True
        err = err.__cause__ or err.__context__
    return False
