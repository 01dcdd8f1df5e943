"""Typed access to an HDF5 file that may be anything: each call says what it expects.

h5py hands back whatever a file holds: a group where a dataset should be, a dangling soft
link, an external link to a file that is not there, a scalar, string or compound dataset,
attribute bytes that are not UTF-8 (returned with surrogate escapes, which fail much later,
far from their cause). Each function here checks one expectation and raises a `SourceError`
naming the file, the HDF5 path and what was found; `reading` turns what the HDF5 library
itself raises on damaged bytes into the same kind of one-line error.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from pipeline.errors import SourceError, os_error_message
from pipeline.sources.filetype import refuse_special

# What the HDF5 library raises for damaged or truncated bytes (h5py maps its errors on these).
H5_ERRORS = (OSError, KeyError, RuntimeError, ValueError, UnicodeError)
NUMERIC_KINDS = "biuf"  # bool, signed, unsigned, float: what becomes an array of numbers


def first_line(exc: BaseException) -> str:
    text = str(exc).strip().strip("'\"").splitlines()
    return (text[0] if text else type(exc).__name__)[:160]


@contextlib.contextmanager
def reading(src: Path, where: str) -> Iterator[None]:
    """Errors of the HDF5 library while reading `where` become one clear SourceError."""
    try:
        yield
    except SourceError:
        raise
    except H5_ERRORS as exc:
        raise SourceError(
            f"{src}: {where} cannot be read: the file is damaged or truncated "
            f"({first_line(exc)}); re-export or re-download it"
        ) from exc


def open_file(src: Path) -> h5py.File:
    if src.is_dir():
        raise SourceError(f"{src}: is a folder; expected a robomimic .hdf5 file")
    if not src.exists():
        raise SourceError(f"{src}: no such file")
    refuse_special(src, "a robomimic .hdf5 file")  # a FIFO would block the open below
    try:
        with src.open("rb") as f:
            f.read(8)
    except OSError as exc:
        raise SourceError(f"cannot read the input: {os_error_message(exc, src)}") from None
    if not h5py.is_hdf5(src):
        raise SourceError(
            f"{src}: not an HDF5 file (no HDF5 signature); expected a robomimic .hdf5"
        )
    try:
        return h5py.File(src, "r")
    except (OSError, RuntimeError, ValueError) as exc:
        raise SourceError(
            f"{src}: cannot be opened as HDF5, truncated or damaged? ({first_line(exc)})"
        ) from None


def _path(parent: h5py.Group, name: str) -> str:
    return f"{parent.name.rstrip('/')}/{name}"


def node(src: Path, parent: h5py.Group, name: str) -> h5py.Group | h5py.Dataset | None:
    """`parent[name]`, None if there is no such link; a broken link is a SourceError."""
    where = _path(parent, name)
    with reading(src, where):
        link = parent.get(name, getlink=True)
        if link is None:
            return None
        try:
            found = parent[name]
        except (KeyError, OSError) as exc:
            if isinstance(link, h5py.SoftLink):
                raise SourceError(
                    f"{src}: {where} is a soft link to {link.path}, which does not exist"
                ) from exc
            if isinstance(link, h5py.ExternalLink):
                raise SourceError(
                    f"{src}: {where} links to {link.path} in the file {link.filename}, which "
                    "cannot be opened; put that file beside this one, or export the dataset "
                    "without external links"
                ) from exc
            raise
    if not isinstance(found, (h5py.Group, h5py.Dataset)):
        raise SourceError(f"{src}: {where} is a {type(found).__name__}; expected data")
    return found


def group(src: Path, parent: h5py.Group, name: str, what: str) -> h5py.Group | None:
    found = node(src, parent, name)
    if found is not None and not isinstance(found, h5py.Group):
        raise SourceError(f"{src}: {_path(parent, name)} is a dataset; expected the {what} group")
    return found


def dataset(src: Path, parent: h5py.Group, name: str, what: str) -> h5py.Dataset | None:
    found = node(src, parent, name)
    if found is not None and not isinstance(found, h5py.Dataset):
        raise SourceError(f"{src}: {_path(parent, name)} is a group; expected the {what} dataset")
    return found


def dataset_at(src: Path, parent: h5py.Group, path: str, what: str) -> h5py.Dataset | None:
    """The dataset at `path` below `parent` (`a/b/c`: through groups `a` and `b`), each link
    checked as `node` checks it; None if a part of the path is not there."""
    *groups, last = path.split("/")
    for name in groups:
        found = group(src, parent, name, "enclosing")
        if found is None:
            return None
        parent = found
    return dataset(src, parent, last, what)


def keys(src: Path, g: h5py.Group) -> list[str]:
    with reading(src, g.name):
        return list(g.keys())


def numeric(src: Path, ds: h5py.Dataset, what: str) -> None:
    """A per-step array of numbers: at least one dimension, a plain numeric dtype."""
    dtype = ds.dtype
    if dtype.fields is not None:
        raise SourceError(
            f"{src}: {ds.name} is a compound dataset ({', '.join(dtype.names or ())}); "
            f"expected {what} as plain numbers"
        )
    if dtype.kind not in NUMERIC_KINDS:
        kind = {"S": "string", "U": "string", "O": "string/variable-length", "V": "opaque"}
        raise SourceError(
            f"{src}: {ds.name} holds {kind.get(dtype.kind, str(dtype))} data; expected {what} "
            "as numbers"
        )
    if ds.ndim == 0:
        raise SourceError(f"{src}: {ds.name} is a scalar; expected {what} with one row per step")


def text(src: Path, obj: h5py.HLObject, name: str) -> str | None:
    """A text attribute (str or bytes), None if absent; not UTF-8 text is a SourceError."""
    where = f"{obj.name}.attrs[{name!r}]"
    with reading(src, where):
        if name not in obj.attrs:
            return None
        value: Any = obj.attrs[name]
    if isinstance(value, np.ndarray) and value.size == 1:
        value = value.reshape(()).item()
    if isinstance(value, np.bytes_ | bytes):
        try:
            return bytes(value).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise SourceError(f"{src}: {where} is not UTF-8 text (byte {exc.start})") from None
    if not isinstance(value, str):
        raise SourceError(f"{src}: {where} is {type(value).__name__}; expected text")
    try:
        value.encode("utf-8")  # h5py returns undecodable bytes as surrogate escapes
    except UnicodeEncodeError as exc:
        raise SourceError(f"{src}: {where} is not UTF-8 text (character {exc.start})") from None
    return value


def json_attr(src: Path, obj: h5py.HLObject, name: str) -> Any:
    value = text(src, obj, name)
    if value is None:
        return None
    try:
        return json.loads(value)
    except (json.JSONDecodeError, RecursionError):
        raise SourceError(f"{src}: {obj.name}.attrs[{name!r}] is not valid JSON") from None


def names(src: Path, ds: h5py.Dataset) -> list[str]:
    """A dataset of names (robomimic's mask/<key>: byte strings), as text."""
    if ds.ndim > 1 or (ds.dtype.kind not in "SUO"):
        raise SourceError(f"{src}: {ds.name} is {ds.dtype} {ds.shape}; expected a list of names")
    with reading(src, ds.name):
        values = np.atleast_1d(ds[()])
    out = []
    for v in values:
        if isinstance(v, bytes | np.bytes_):
            try:
                out.append(bytes(v).decode("utf-8"))
            except UnicodeDecodeError:
                raise SourceError(f"{src}: {ds.name} holds a name that is not UTF-8") from None
        else:
            out.append(str(v))
    return out
