"""Loading mmdetection3d's info pickles without running what a pickle may name.

mmdet3d ships poses, intrinsics and boxes of ScanNet scenes in ``scannet_infos*.pkl``: Python
pickles of dicts, lists, strings and numpy arrays. Unpickling can call any importable function,
so the only way in is :class:`NumpyOnlyUnpickler`, which resolves nothing but numpy's array
reconstruction and ``OrderedDict``; anything else is refused. Used by the ScanNet mmdet3d reader
(``tagmap.readers.scannet``) and the evaluation's ScanNet loader (``tagmap.evaluation.scannet``).
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

from tagmap.errors import InputError


class NumpyOnlyUnpickler(pickle.Unpickler):
    """mmdet3d's info pickles hold only dicts, lists, strings and numpy arrays: refuse anything else."""

    ALLOWED = {
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("collections", "OrderedDict"),
        ("_codecs", "encode"),  # how protocol-2 pickles store raw bytes
    }

    def find_class(self, module: str, name: str):
        if (module, name) in self.ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}")


def load_numpy_pickle(path: str | Path) -> Any:
    """The content of a plain data pickle, or one InputError line naming the file."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            return NumpyOnlyUnpickler(fh).load()
    except FileNotFoundError:
        raise InputError(f"{p}: not found") from None
    except (pickle.UnpicklingError, EOFError, AttributeError, ValueError, TypeError, IndexError) as exc:
        raise InputError(
            f"{p}: not a plain mmdet3d info pickle ({exc}); only dicts, lists and numpy arrays are loaded"
        ) from None
