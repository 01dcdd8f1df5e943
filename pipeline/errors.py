"""Errors a user can cause.

Every error that bad input, a bad config or a missing model can produce is a subclass of
`S2Error`; its message names the file, episode, topic or key involved and says what to do.
The CLI and the stage scripts print it as one line and exit with status 2.
"""

from __future__ import annotations


class S2Error(Exception):
    """Root of every error a user can cause; the message is meant for a person."""


class ConfigError(S2Error):
    """params.yaml (or a command-line option) is missing a key, misspells one or has a bad value."""


class SourceError(S2Error):
    """An input recording (HDF5 file, bag) cannot be imported as it is."""


class StoreError(S2Error):
    """A zarr store is missing, of an unknown kind or version, or in the way of an output."""


class ModelError(S2Error):
    """A model cannot be found or loaded."""


_ERRNO_ADVICE = {
    "ENOENT": "no such file or folder",
    "EACCES": "permission denied; check its permissions and those of its folder",
    "EPERM": "operation not permitted; check its permissions and those of its folder",
    "ENOSPC": "no space left on the device; free some space and run again",
    "EDQUOT": "disk quota exceeded; free some space and run again",
    "EROFS": "the file system is read-only; write the output elsewhere",
    "EISDIR": "is a folder, where a file was expected",
    "ENOTDIR": "part of this path is not a folder",
    "EEXIST": "already exists",
    "ENOTEMPTY": "the folder is not empty",
    "EMFILE": "too many open files; raise the limit (ulimit -n) and run again",
    "ENFILE": "too many open files on the system; run again later",
    "EIO": "input/output error: the disk or the file may be damaged",
    "ENAMETOOLONG": "the name is too long",
    "ELOOP": "too many levels of symbolic links",
    "EXDEV": "cannot move across file systems",
    "ENXIO": "no such device",
    "ETXTBSY": "the file is busy",
    "EFBIG": "file too large for the file size limit (ulimit -f) or the file system",
}


def os_error_message(exc: OSError, path: object = None) -> str:
    """An OSError as `<path>: <what happened and what to do>`, without `[Errno N]`."""
    import errno

    name = errno.errorcode.get(exc.errno or -1, "")
    what = _ERRNO_ADVICE.get(name) or (exc.strerror or str(exc) or type(exc).__name__).lower()
    where = exc.filename if exc.filename is not None else path
    if exc.filename2 is not None:
        where = f"{exc.filename} -> {exc.filename2}"
    return f"{where}: {what}" if where is not None else what


def write_failure(exc: BaseException) -> str | None:
    """What a failed write says, in words: an OSError as `os_error_message` puts it (without
    the file, which the caller names), HDF5's errno (h5py raises its error stack as an OSError
    or RuntimeError), or SQLite's own (a ROS2 bag's database); None when `exc` is none of
    these."""
    import re
    import sqlite3

    hdf5 = re.search(r"errno = (\d+)", str(exc))  # HDF5's error stack, raised by h5py
    if hdf5 and not (isinstance(exc, OSError) and exc.errno):
        exc = OSError(int(hdf5[1]), str(exc))
    if isinstance(exc, OSError):
        text = os_error_message(exc, None)
        if exc.filename is not None:  # the caller names the file as the user knows it
            text = text.split(": ", 1)[-1]
        return text[:300]
    if isinstance(exc, sqlite3.Error):
        if getattr(exc, "sqlite_errorname", "") == "SQLITE_FULL":
            return _ERRNO_ADVICE["ENOSPC"]
        return f"the database refused it ({str(exc).strip()[:200] or type(exc).__name__})"
    return None
