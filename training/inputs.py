"""The stages' own files read back as a later stage's input: one cut off (a copy or a run stopped part-way, a
full disk) or not of the kind named raises a ShapeMaskError naming it and the stage that makes it again, not a
zipfile or mmap traceback."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from shapemask_studio.core.errors import ShapeMaskError

#: what np.load raises for an .npy file that is cut off (its header names more than it holds) or not one
_UNREADABLE = (ValueError, EOFError)


def load_npz(path: Path, what: str, remedy: str):
    """``np.load`` of an .npz file (its arrays read lazily, as np.load gives them); ``what`` it should be (e.g.
    ``"features file"``) and ``remedy``, what makes it again (``"run extract-features again"``), for the error.
    A missing file raises OSError as before."""
    # (asked first: np.load leaves the file of a zip it cannot read open; a cut-off zip has lost its directory,
    # which is at its end)
    if Path(path).is_file() and not zipfile.is_zipfile(path):
        raise ShapeMaskError(f"{path} is cut off or not a {what}: {remedy}")
    return np.load(path)


def shard_shape(path: Path) -> tuple[int, ...] | None:
    """The shape of a stored .npy array (memory-mapped, nothing read), or None where the file is cut off (its
    header names more than it holds) or not an array file."""
    try:
        return tuple(np.load(path, mmap_mode="r").shape)
    except (*_UNREADABLE, OSError):  # (OSError: mmap of an empty file)
        return None
