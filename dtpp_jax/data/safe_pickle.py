"""A restricted unpickler for data files from strangers (ScenarioNet `.pkl` scenarios).

`pickle.load` runs whatever callable a file names; this loader resolves only the few globals
that numpy arrays, numpy dtypes/scalars and builtin containers need, so loading a file can
build data but never run code. Everything else raises `UnsafePickleError` naming the file and
the class. Files pickled by NumPy 2 name `numpy._core`, older ones `numpy.core`: both spellings
map to whichever module the installed numpy has.
"""
from __future__ import annotations

import _compat_pickle
import io
import os
import pickle
from typing import Any, Callable

import numpy as np


class UnsafePickleError(ValueError):
    """A pickle refers to a global outside the allow-list (the message names file and class)."""


class CorruptPickleError(ValueError):
    """A pickle that cannot be read (truncated, garbled, not a pickle); names the file."""


# Refuse files larger than this unless the caller raises the limit (a ScenarioNet scenario is
# a few MB); the whole file is read into memory before unpickling.
DEFAULT_MAX_BYTES = 512 * 1024 * 1024


def _numpy_multiarray() -> Any:
    try:  # NumPy >= 2
        from numpy._core import multiarray
    except ImportError:  # pragma: no cover - NumPy 1.x
        from numpy.core import multiarray
    return multiarray


def _numpy_numeric() -> Any:
    try:
        from numpy._core import numeric
    except ImportError:  # pragma: no cover - NumPy 1.x
        from numpy.core import numeric
    return numeric


def _allowed_globals() -> dict[tuple[str, str], Callable[..., Any] | type]:
    """(module, name) -> object, for both numpy module spellings."""
    multiarray = _numpy_multiarray()
    numpy_objects = {
        "multiarray._reconstruct": multiarray._reconstruct,
        "multiarray.scalar": multiarray.scalar,
        "numeric._frombuffer": getattr(_numpy_numeric(), "_frombuffer", None),
    }
    allowed: dict[tuple[str, str], Any] = {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        # Pure data constructors that protocols 0-2 reference by name.
        ("builtins", "set"): set,
        ("builtins", "frozenset"): frozenset,
        ("builtins", "complex"): complex,
        ("builtins", "slice"): slice,
        ("builtins", "bytearray"): bytearray,
        ("_codecs", "encode"): _latin1_encode,
    }
    for prefix in ("numpy.core", "numpy._core"):
        for dotted, obj in numpy_objects.items():
            module, name = dotted.rsplit(".", 1)
            if obj is not None:
                allowed[(f"{prefix}.{module}", name)] = obj
    return allowed


def _latin1_encode(text: str, encoding: str = "latin1") -> bytes:
    """Stand-in for `_codecs.encode` as protocol-2 pickles of bytes use it (strings only)."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise TypeError(f"_codecs.encode called with ({type(text).__name__}, {encoding!r}); "
                        f"only (str, 'latin1') is allowed")
    return text.encode("latin1")


_ALLOWED = _allowed_globals()


class _RestrictedUnpickler(pickle.Unpickler):
    """An Unpickler whose globals come only from the allow-list."""

    def __init__(self, file: io.BufferedIOBase, *, source: str):
        super().__init__(file)
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 names (protocols 0-2 write __builtin__.set), mapped as pickle.Unpickler does.
        module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        obj = _ALLOWED.get((module, name))
        if obj is None:
            raise UnsafePickleError(f"{self._source}: refusing to load global "
                                    f"'{module}.{name}' (only numpy arrays, dtypes, scalars and "
                                    f"builtin containers are allowed)")
        return obj

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(f"{self._source}: refusing persistent id {pid!r}")


def loads(data: bytes, *, source: str = "<bytes>") -> Any:
    """Unpickle `data` (bytes) with the allow-list; `source` names it in errors.

    Raises UnsafePickleError for a disallowed global, CorruptPickleError for anything unreadable.
    """
    try:
        return _RestrictedUnpickler(io.BytesIO(data), source=source).load()
    except UnsafePickleError:
        raise
    except RecursionError as err:
        raise CorruptPickleError(f"{source}: pickle nests too deeply ({err})") from err
    except Exception as err:  # noqa: BLE001 - any failure of a garbled stream is "corrupt"
        # UnpicklingError, EOFError, ValueError, TypeError, KeyError, IndexError, MemoryError...
        raise CorruptPickleError(f"{source}: not a readable pickle "
                                 f"({type(err).__name__}: {err})") from err


def load(path: str | os.PathLike, *, max_bytes: int = DEFAULT_MAX_BYTES) -> Any:
    """Load one pickle file without running code from it.

    Args:
      path: the file.
      max_bytes: refuse larger files (the file is read into memory first).
    Returns: the unpickled object (plain containers, str/int/float, numpy arrays/scalars).
    Raises: FileNotFoundError (missing), CorruptPickleError (too large, truncated, garbled),
      UnsafePickleError (refers to a global outside the allow-list).
    """
    source = os.fspath(path)
    size = os.path.getsize(source)
    if size > max_bytes:
        raise CorruptPickleError(f"{source}: {size} bytes exceeds the limit of {max_bytes}")
    with open(source, "rb") as handle:
        data = handle.read()
    return loads(data, source=source)
