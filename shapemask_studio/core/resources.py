"""Locate the shipped ``resources/`` folder, in a source checkout or an installed wheel."""

from __future__ import annotations

import hashlib
import os
from importlib import resources as _ilr
from pathlib import Path

from shapemask_studio.core.errors import ShapeMaskError

ENV_VAR = "SHAPEMASK_RESOURCES"


def resources_dir() -> Path:
    """Return the folder that holds ``body_space.npz`` and ``weights/``.

    Order: ``$SHAPEMASK_RESOURCES``, the repository's top-level ``resources/``
    (source checkout or editable install: the folder beside ``pyproject.toml``), then the copy inside the
    wheel. (Installed, the package's parent is site-packages, where a ``resources/`` folder may be another
    package's.)
    """
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env)
    root = Path(__file__).resolve().parents[2]
    if (root / "resources").is_dir() and (root / "pyproject.toml").is_file():
        return root / "resources"
    try:
        return Path(str(_ilr.files("shapemask_studio.resources")))
    except ModuleNotFoundError as exc:  # pragma: no cover - broken install
        raise ShapeMaskError("cannot find the shipped resources folder") from exc


def resource_path(*parts: str, must_exist: bool = True) -> Path:
    """Path of one shipped file; a clear error if it is missing."""
    path = resources_dir().joinpath(*parts)
    if must_exist and not path.exists():
        raise ShapeMaskError(
            f"missing resource {path}; rebuild it with `python -m training all` "
            f"or point ${ENV_VAR} at a resources folder"
        )
    return path


def sha256_of(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
