"""Atomic file writes: a temporary file in the destination folder, then ``os.replace``, so an
interrupted write never leaves a half-written file under the final name; and pickles that
numpy 1 and numpy 2 both load (``dump_portable_pickle`` / ``write_portable_pickle``)."""

from __future__ import annotations

import contextlib
import io
import operator
import os
import pickle
import tempfile
from pathlib import Path
from typing import Callable, Iterator, Sequence, Union

import numpy as np

PathLike = Union[str, Path]


class CameraImageError(ValueError):
    """A camera image is missing, corrupt or of an unexpected dtype/shape (raised by the image
    readers of ``data/cameras.py`` and by the feature cache of ``devkit/training.py``)."""


def _read_umask() -> int:
    # os.umask can only be read by setting it; done once, at import (normally single-threaded),
    # so no later write races a thread that creates files meanwhile
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()
NEW_FILE_MODE = 0o666 & ~_UMASK  # what open() / Path.write_bytes give a new file


@contextlib.contextmanager
def atomic_path(path: PathLike, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed to ``path``, on any
    error it is removed.

    The temporary file exists (empty) when the path is yielded. ``suffix`` ends its name, for
    writers that pick the format from the extension. On success the file gets the mode a newly
    created file gets (``0o666 & ~umask``, the umask as read when this module was imported), not
    ``mkstemp``'s 0600, whether or not ``path`` existed before; a writer that removed the
    temporary file and recreated it is treated the same."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(handle)
    try:
        yield Path(temporary)
        os.chmod(temporary, NEW_FILE_MODE)
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)


def atomic_write_bytes(path: PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


# --------------------------------------------------------------------------------------------
# Output paths: never an input, never a file of another kind unless forced
# --------------------------------------------------------------------------------------------


class UsageError(ValueError):
    """A bad argument, input or output path, with a message that names it: ``wajepa`` prints the
    message alone (no traceback) and exits with code 2."""


class OutputPathError(UsageError):
    """An output path that would replace one of the command's inputs, a directory, or a file of
    another kind (``check_output_file``, ``check_output_dir``)."""


def file_kind(path: PathLike) -> str:
    """What an existing file holds, from its first bytes: ``empty``, ``pickle``, ``zip`` (a torch
    checkpoint), ``gzip``, ``JPEG``, ``PNG``, ``score CSV`` (a header with ``token`` and
    ``valid``), ``JSON``, ``text`` or ``binary``. Enough to tell our outputs from the inputs a
    command could be pointed at by mistake."""
    with open(path, "rb") as handle:
        head = handle.read(4096)
    if not head:
        return "empty"
    for magic, kind in ((b"\x80", "pickle"), (b"PK\x03\x04", "zip"), (b"\x1f\x8b", "gzip"),
                        (b"\xff\xd8\xff", "JPEG"), (b"\x89PNG", "PNG")):
        if head.startswith(magic):
            return kind
    if b"\x00" in head:
        return "binary"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        # a multi-byte character cut at 4096 bytes is still text
        text = head[:-4].decode("utf-8", errors="strict") if len(head) == 4096 else None
        if text is None:
            return "binary"
    first_line = text.lstrip("\ufeff").split("\n", 1)[0]
    header = {cell.strip().strip('"') for cell in first_line.split(",")}
    if {"token", "valid"} <= header:
        return "score CSV"
    if text.lstrip("\ufeff \t\r\n")[:1] in ("{", "["):
        return "JSON"
    return "text"


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (yet)
        return False


def check_output_file(out: PathLike, inputs: Sequence[PathLike] = (), kinds: Sequence[str] = ("text",),
                      force: bool = False, option: str = "--out") -> Path:
    """Refuse (``OutputPathError`` naming ``option`` and the path) an output file that is a
    directory, is one of ``inputs`` (the same file by ``os.path.samefile``: a hard link or
    another name counts; an input directory counts for every file under it), is an existing file
    whose ``file_kind`` is not one of ``kinds`` (unless ``force``), or lies in a folder that
    cannot be written. Call it before any work, so that a refused run has changed nothing."""
    out = Path(out)
    if out.is_dir():
        raise OutputPathError(f"{option} {out}: is a directory; expected the path of a file to write")
    for given in inputs:
        given = Path(given)
        if _same_file(out, given) or (given.is_dir() and out.exists() and _is_under(out, given)):
            raise OutputPathError(f"{option} {out} is one of this command's inputs ({given}); writing it would "
                                  "replace that input. Choose another output path")
    if out.exists() and not force:
        kind = file_kind(out)
        if kind != "empty" and kind not in kinds:
            raise OutputPathError(f"{option} {out} already holds a {kind} file, and this command writes "
                                  f"{' or '.join(kinds)}; choose another path, or pass --force to replace it")
    _check_writable(out.parent if str(out.parent) else Path("."), option, out)
    return out


def check_output_dir(out: PathLike, inputs: Sequence[PathLike] = (), option: str = "--out") -> Path:
    """Refuse (``OutputPathError``) an output folder that is an existing file, is one of ``inputs``
    (by ``os.path.samefile``) or cannot be created or written."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputPathError(f"{option} {out}: is a file ({file_kind(out)}), not a folder; "
                              "give the folder to write into")
    for given in inputs:
        if _same_file(out, Path(given)):
            raise OutputPathError(f"{option} {out} is one of this command's inputs ({given}); choose another folder")
    existing = out
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if existing.exists() and not existing.is_dir():
        raise OutputPathError(f"{option} {out}: {existing} is a file, so the folder cannot be created")
    _check_writable(existing, option, out)
    return out


def _is_under(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
    except ValueError:
        return False
    return True


def _check_writable(folder: Path, option: str, out: Path) -> None:
    if folder.is_dir() and not os.access(folder, os.W_OK | os.X_OK):
        raise OutputPathError(f"{option} {out}: the folder {folder} is not writable")


# --------------------------------------------------------------------------------------------
# Pickles readable by numpy 1 and numpy 2
# --------------------------------------------------------------------------------------------


class _Call:
    """Pickles as ``func(*args)``: lets a reduction nest one call inside another."""

    def __init__(self, func: Callable, args: tuple):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


class PortablePickler(pickle.Pickler):
    """A pickler whose output names only ``numpy.array``, ``numpy.reshape``, ``numpy.dtype`` and
    ``_operator.getitem`` for numpy data, never ``numpy._core`` (numpy 2) or ``numpy.core``
    (numpy 1), so the file loads under both majors like a real OpenScene pickle does (NAVSIM
    pins numpy 1.23.4; numpy 1 cannot import ``numpy._core.*``).

    - array ``a`` -> ``numpy.reshape(numpy.array(a.ravel().tolist(), a.dtype.str), a.shape)``:
      ``tolist`` gives Python scalars that convert back exactly for bool/int/uint/float/complex
      dtypes, and the reshape restores 0-d and empty shapes such as (0, 7);
    - numpy scalar ``x`` -> ``operator.getitem(<0-d array of x>, ())``, which gives back the
      numpy scalar type itself (``numpy.bool`` is not a name under numpy 1.24-1.26);
    - ``numpy.dtype`` -> ``numpy.dtype(d.str)``.
    """

    def reducer_override(self, obj):
        if isinstance(obj, np.ndarray):
            if obj.dtype.fields is not None or obj.dtype.kind in "VMm":
                raise TypeError(f"dump_portable_pickle: arrays of dtype {obj.dtype} are not supported "
                                "(expected bool, integer, float, complex, string or object arrays)")
            values = np.asarray(obj).ravel().tolist()
            if obj.dtype.kind == "O" and any(isinstance(v, (list, tuple, dict, set, np.ndarray)) for v in values):
                # numpy.array would turn nested containers into extra dimensions
                raise TypeError("dump_portable_pickle: object arrays must hold scalars (str, numbers, None), "
                                "found a container element")
            flat = _Call(np.array, (values, obj.dtype.str))
            return np.reshape, (flat, tuple(int(d) for d in obj.shape))
        if isinstance(obj, np.generic):
            return operator.getitem, (np.asarray(obj), ())
        if isinstance(obj, np.dtype):
            if obj.fields is not None:
                raise TypeError(f"dump_portable_pickle: structured dtype {obj} is not supported")
            return np.dtype, (obj.str,)
        return NotImplemented


def dump_portable_pickle(obj: object) -> bytes:
    """``pickle.dumps(obj)`` that numpy 1 and numpy 2 can both load (see ``PortablePickler``)."""
    buffer = io.BytesIO()
    PortablePickler(buffer, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
    return buffer.getvalue()


def write_portable_pickle(path, obj: object) -> None:
    """Write ``dump_portable_pickle(obj)`` to ``path`` atomically (temporary name in the same
    folder, then renamed)."""
    atomic_write_bytes(path, dump_portable_pickle(obj))


# --------------------------------------------------------------------------------------------
# JPEG files
# --------------------------------------------------------------------------------------------

try:  # libjpeg-turbo bindings: optional (a NAVSIM environment may lack them)
    import simplejpeg
except ImportError:  # pragma: no cover - depends on the environment
    simplejpeg = None


def encode_jpeg(image_hwc: np.ndarray, quality: int = 90, subsampling: str = "420") -> bytes:
    """One HxWx3 uint8 RGB image -> JPEG bytes (chroma ``subsampling`` "420" or "444"): libjpeg-turbo
    via simplejpeg, else PIL (a NAVSIM environment may lack simplejpeg)."""
    if subsampling not in ("420", "444"):
        raise ValueError(f"subsampling must be '420' or '444', got {subsampling!r}")
    if simplejpeg is not None:
        return simplejpeg.encode_jpeg(image_hwc, quality=quality, colorspace="RGB", colorsubsampling=subsampling)
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image_hwc).save(buffer, format="JPEG", quality=quality, subsampling=f"{subsampling[0]}:{subsampling[1]}:{subsampling[2]}")
    return buffer.getvalue()


