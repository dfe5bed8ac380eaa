"""Atomic file writes: a temporary file in the destination folder, then ``os.replace``, so an
interrupted write never leaves a half-written file under the final name; pickles that
numpy 1 and numpy 2 both load (``dump_portable_pickle`` / ``write_portable_pickle``); and the
one restricted unpickler every pickle we read goes through (``load_pickle`` / ``loads_pickle``:
data is never code, see ``RestrictedUnpickler``); and ``folder_lock``, so that two runs never write one
output folder at once."""

from __future__ import annotations

import _compat_pickle
import contextlib
import hashlib
import importlib
import io
import operator
import os
import pickle
import socket
import tempfile
import time
from pathlib import Path
from typing import IO, Callable, FrozenSet, Iterator, Optional, Sequence, Set, Tuple, Union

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


def file_sha256(path: PathLike) -> str:
    """The sha256 hex digest of a file's bytes (what ``sha256sum`` prints), read in 1-MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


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


class FolderInUseError(UsageError):
    """Another process holds the folder's lock (``folder_lock``)."""


@contextlib.contextmanager
def folder_lock(folder: PathLike, command: str, lock: Optional[PathLike] = None) -> Iterator[Path]:
    """Hold the lock file ``lock`` (default ``folder/.lock``) while the block runs, so that two runs of ``command``
    never write ``folder`` at once; ``FolderInUseError`` names the folder and the holder (process id, host, start
    time, which the holder writes into the file) when another process holds it.

    The lock is the kernel's (``fcntl.flock``, exclusive), so it ends with its holder however the holder ends
    (``kill -9``, a node lost to a cluster's scheduler): a stopped run never leaves a lock to delete by hand, and a
    lock file a killed run left is simply taken. Linux carries ``flock`` over NFS as a byte-range lock, so runs on
    two hosts sharing the folder see each other too. The file is removed when the block ends; a run that locked a
    file since removed (it opened the name before the holder removed it) tries again on the file now there. Where
    ``fcntl`` is missing (Windows) the block runs unlocked."""
    path = Path(lock) if lock is not None else Path(folder) / ".lock"
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not a platform NAVSIM runs on
        yield path
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        handle = open(path, "a+", encoding="utf-8")
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.seek(0)
            holder = " ".join(handle.read().split()) or "a process that has not written its name yet"
            handle.close()
            raise FolderInUseError(f"{folder}: another {command} is writing this folder ({holder}, lock {path}); "
                                   "wait for it to end, or choose another folder") from None
        try:
            same = os.path.samestat(os.fstat(handle.fileno()), os.stat(path))
        except FileNotFoundError:
            same = False
        if same:
            break
        handle.close()  # the holder removed the file we opened: lock the one now there
    try:
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()} on {socket.gethostname()}, since "
                     f"{time.strftime('%Y-%m-%d %H:%M:%S', time.localtime())}\n")
        handle.flush()
        yield path
    finally:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()  # while still locked, so no one locks the old file after us
        handle.close()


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
# Restricted unpickling: data is never code
# --------------------------------------------------------------------------------------------
#
# A pickle names the callables that rebuild it (``module.qualname``) and ``pickle.load`` imports
# and calls whatever it names, ``os.system`` included. ``RestrictedUnpickler`` resolves only the
# names of an allow-list. Each group below lists what a real file kind was found to contain
# (read with a recording unpickler, not guessed); plain containers and scalars (dict, list,
# tuple, str, bytes, int, float, bool, None) are pickle opcodes and need no name at all.

#: Builtins that protocols 0-3 name: sets and frozensets (protocol < 4), bytes (protocol < 3
#: writes ``_codecs.encode(text, "latin1")``, and ``bytes()`` when empty), bytearray and complex
#: (any protocol), and the ``OrderedDict`` of a pickled torch tensor's backward hooks.
BUILTIN_CLASSES: FrozenSet[str] = frozenset({
    "builtins.set", "builtins.frozenset", "builtins.bytes", "builtins.bytearray", "builtins.complex",
    "_codecs.encode", "collections.OrderedDict",
})

#: numpy's own array, dtype and scalar reconstruction (``pickle.dump`` of numpy data), in both
#: spellings: numpy 1 writes ``numpy.core.*`` and numpy 2 ``numpy._core.*``; either is read from
#: the numpy installed (``_resolve``). ``_reconstruct`` is protocols 2-4 and object arrays,
#: ``_frombuffer`` protocol 5; ``scalar`` is a numpy scalar (e.g. OpenScene's float64 quaternion
#: components). Plus what ``PortablePickler`` writes: ``numpy.array``, ``numpy.reshape``,
#: ``_operator.getitem``.
NUMPY_CLASSES: FrozenSet[str] = frozenset({
    "numpy.ndarray", "numpy.dtype",
    "numpy.core.multiarray._reconstruct", "numpy.core.multiarray.scalar", "numpy.core.numeric._frombuffer",
    "numpy._core.multiarray._reconstruct", "numpy._core.multiarray.scalar", "numpy._core.numeric._frombuffer",
    "numpy.array", "numpy.reshape", "_operator.getitem",
})

#: A pickled torch tensor (NAVSIM's feature cache, ``Dict[str, Tensor]`` per builder): the
#: tensor is ``torch._utils._rebuild_tensor_v2(storage, ...)`` and its storage
#: ``torch.storage._load_from_bytes(bytes)``, whose bytes are a whole ``torch.save`` file that
#: torch itself would load with ``weights_only=False``; here they are loaded with
#: ``weights_only=True`` (``_load_storage_weights_only``).
TORCH_TENSOR_CLASSES: FrozenSet[str] = frozenset({
    "torch._utils._rebuild_tensor_v2", "torch.storage._load_from_bytes",
})

#: A NAVSIM submission pickle (``{token: Trajectory}``): the devkit's classes, or our stand-ins
#: of the same name where the devkit is not installed.
TRAJECTORY_CLASSES: FrozenSet[str] = frozenset({
    "navsim.common.dataclasses.Trajectory",
    "nuplan.planning.simulation.trajectory.trajectory_sampling.TrajectorySampling",
    "navsim_wajepa.devkit.standins.Trajectory",
    "navsim_wajepa.devkit.standins.TrajectorySampling",
})

#: A synthetic-world record (``synthetic_world/<split>/<log>.pkl``): its lane, road and area
#: polygons are shapely 2 geometries, pickled as ``shapely.io.from_wkb(bytes)``.
SHAPELY_CLASSES: FrozenSet[str] = frozenset({"shapely.io.from_wkb"})

#: What OpenScene logs, synthetic-scene pickles, partial sampling results and the HUGSIM pipe may
#: hold; the other kinds add their group.
DATA_CLASSES: FrozenSet[str] = BUILTIN_CLASSES | NUMPY_CLASSES
FEATURE_CACHE_CLASSES: FrozenSet[str] = DATA_CLASSES | TORCH_TENSOR_CLASSES
SUBMISSION_CLASSES: FrozenSet[str] = DATA_CLASSES | TRAJECTORY_CLASSES
WORLD_RECORD_CLASSES: FrozenSet[str] = DATA_CLASSES | SHAPELY_CLASSES


class UnsafePickleError(pickle.UnpicklingError, ValueError):
    """A pickle names a class or function outside the allow-list; nothing it names was called.

    ``source`` is the file (or pipe) and ``name`` the refused ``module.qualname``. A ValueError
    too, so commands that report bad input as ValueError report this one the same way."""

    def __init__(self, source: str, name: str):
        self.source, self.name = source, name
        super().__init__(
            f"{source}: refused to unpickle {name}: it is not on the allow-list of this kind of data file "
            "(builtin containers and scalars, numpy arrays, dtypes and scalars, and the few classes our and "
            "OpenScene's files hold: see navsim_wajepa.fileio). A data file is never code: nothing it names "
            "was imported or called. Do not open it with plain pickle unless you know who wrote it"
        )


class UnreadablePickleError(pickle.UnpicklingError, ValueError):
    """A file (or message) is not a whole pickle: truncated, or not a pickle at all. Names ``source``;
    ``__cause__`` is what ``pickle`` raised (``EOFError`` or "pickle data was truncated" when cut short)."""

    def __init__(self, source: str, error: BaseException):
        self.source = source
        super().__init__(f"{source}: not a readable pickle (truncated, or not a pickle): {type(error).__name__}: {error}")


class AllowedClassMissingError(pickle.UnpicklingError, ValueError):
    """An allowed name that does not import here (e.g. NAVSIM's ``Trajectory`` without the devkit)."""


def _numpy_core() -> str:
    return "numpy._core" if int(np.__version__.split(".")[0]) >= 2 else "numpy.core"


def _load_storage_weights_only(data: bytes):
    """``torch.storage._load_from_bytes`` with ``weights_only=True`` (torch's own passes False)."""
    import torch

    return torch.load(io.BytesIO(data), weights_only=True)


def _resolve(module: str, name: str) -> object:
    """The object an allowed ``module.name`` stands for, from the libraries installed."""
    if (module, name) == ("torch.storage", "_load_from_bytes"):
        return _load_storage_weights_only
    for prefix in ("numpy.core.", "numpy._core."):  # numpy 1 and 2 spell these modules differently
        if module.startswith(prefix):
            module = _numpy_core() + "." + module[len(prefix):]
    target: object = importlib.import_module(module)
    for part in name.split("."):
        target = getattr(target, part)
    return target


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only the names in ``allowed`` (``module.qualname``) and raises
    ``UnsafePickleError`` naming ``source`` and the class for any other, before importing it.

    ``found`` collects the allowed names the pickle used (``wajepa check-data`` reports them)."""

    def __init__(self, file: IO[bytes], source: str, allowed: FrozenSet[str] = DATA_CLASSES):
        super().__init__(file)
        self.source, self.allowed = source, allowed
        self.found: Set[str] = set()

    def find_class(self, module: str, name: str) -> object:
        # protocols 0-2 write Python 2's names (``__builtin__.set``); the plain unpickler maps
        # them to Python 3's inside the ``find_class`` this method replaces, so it is done here
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        elif module in _compat_pickle.IMPORT_MAPPING:
            module = _compat_pickle.IMPORT_MAPPING[module]
        qualified = f"{module}.{name}"
        if qualified not in self.allowed:
            raise UnsafePickleError(self.source, qualified)
        self.found.add(qualified)
        try:
            return _resolve(module, name)
        except (ImportError, AttributeError) as error:
            raise AllowedClassMissingError(
                f"{self.source}: {qualified} is allowed but cannot be imported here ({error}); "
                "is the library that wrote this file installed?"
            ) from error


def _source_name(file: object, source: Optional[str]) -> str:
    if source is not None:
        return source
    return str(getattr(file, "name", "<pickle stream>"))


def load_pickle(file: Union[PathLike, IO[bytes]], allowed: FrozenSet[str] = DATA_CLASSES,
                source: Optional[str] = None) -> object:
    """Unpickle a path or a binary file object through ``RestrictedUnpickler``.

    ``source`` names the data in errors (default: the path or the file object's name). A
    refused name raises ``UnsafePickleError``, a truncated or non-pickle file
    ``UnreadablePickleError`` (both name ``source``); an unreadable file raises its ``OSError``."""
    return load_pickle_recording(file, allowed, source)[0]


def load_pickle_recording(file: Union[PathLike, IO[bytes]], allowed: FrozenSet[str] = DATA_CLASSES,
                          source: Optional[str] = None) -> Tuple[object, Set[str]]:
    """``load_pickle`` that also returns the allowed names the pickle used."""
    if isinstance(file, (str, Path)):
        with open(file, "rb") as handle:
            return load_pickle_recording(handle, allowed, str(file) if source is None else source)
    unpickler = RestrictedUnpickler(file, _source_name(file, source), allowed)
    try:
        return unpickler.load(), unpickler.found
    except (UnsafePickleError, AllowedClassMissingError, OSError):
        raise
    except Exception as error:  # garbage bytes raise many types: EOFError, UnpicklingError, KeyError, ...
        raise UnreadablePickleError(unpickler.source, error) from error


def loads_pickle(data: bytes, allowed: FrozenSet[str] = DATA_CLASSES, source: str = "<pickle bytes>") -> object:
    """``load_pickle`` of bytes (a message from a pipe, a blob)."""
    return load_pickle(io.BytesIO(data), allowed, source)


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


