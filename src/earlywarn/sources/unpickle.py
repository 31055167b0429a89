"""A restricted unpickler: Python's plain data types and numpy arrays, nothing else.

A pickle is a program: loading one calls whatever globals it names (``os.system`` included).
Released rollouts come as pickles (``actprobe_pkl``), so they are loaded with
:class:`RestrictedUnpickler`, whose ``find_class`` admits only

* the builtins' data types (``bool``, ``int``, ``float``, ``complex``, ``str``, ``bytes``,
  ``bytearray``, ``list``, ``tuple``, ``dict``, ``set``, ``frozenset``, ``slice``, ``range``),
  and ``_codecs.encode``, which protocol-2 pickles use to spell bytes;
* numpy's array reconstruction: ``numpy(.core|._core).multiarray._reconstruct`` and ``.scalar``,
  ``numpy.ndarray``, ``numpy.dtype`` (``numpy._core`` is numpy 2's name, which the released files
  use; it maps onto this numpy's functions).

Any other global, and any persistent id, stops the load with one line naming the file and the
global (:class:`~earlywarn.sources.base.SourceError`), before the global is imported.
"""
from __future__ import annotations

import _codecs
import builtins
import pickle
from pathlib import Path

import numpy as np

from earlywarn.sources.base import SourceError

_BUILTINS = ("bool", "int", "float", "complex", "str", "bytes", "bytearray", "list", "tuple", "dict", "set",
             "frozenset", "slice", "range")
_multiarray = np.core.multiarray
#: (module, name) -> the object it loads as
ALLOWED = {
    **{("builtins", n): getattr(builtins, n) for n in _BUILTINS},
    ("_codecs", "encode"): _codecs.encode,
    **{(f"{m}.multiarray", n): getattr(_multiarray, n) for m in ("numpy.core", "numpy._core")
       for n in ("_reconstruct", "scalar")},
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
}


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` whose globals are :data:`ALLOWED` only (module docstring)."""

    def __init__(self, fh, path: Path | str):
        super().__init__(fh)
        self._path = path

    def find_class(self, module: str, name: str):
        obj = ALLOWED.get((module, name))
        if obj is None:
            raise SourceError(f"source: {self._path}: the pickle names the global {module}.{name}, which is not "
                              f"allowed (only builtins' data types and numpy arrays are admitted); nothing was imported")
        return obj

    def persistent_load(self, pid):
        raise SourceError(f"source: {self._path}: the pickle holds a persistent id, which is not allowed; "
                          f"nothing was imported")


def load_pickle(path: str | Path):
    """The object pickled in ``path``, read with :class:`RestrictedUnpickler`; a file that is
    not a whole pickle is one line naming it."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return RestrictedUnpickler(fh, path).load()
    except SourceError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError,
            KeyError, MemoryError) as err:
        raise SourceError(f"source: {path} is not a readable pickle ({type(err).__name__}: {err})") from None
