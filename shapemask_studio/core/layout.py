"""Which lateral layout a lateral mask was drawn in: the whole side silhouette or the paper's.

DESIGN.md fixes the paper's lateral layout (the arms and the right leg left out, the profile closed);
the shipped networks read the whole side silhouette, as a photo from the side shows it
(:data:`~shapemask_studio.core.masks.LATERAL_LAYOUTS`, MODEL_CARD.md "v14"). A mask of one layout
read by networks of the other gives a body about twice as far off. So the shipped weights come with a
set for each layout, and this reader tells from the framed lateral input which one to use.

The reader is a logistic regression over the framed input's coverage averaged over 4x4-pixel cells
(32x32 numbers), fitted by ``python -m training layout`` on bodies of the training split rendered in
both layouts, clean, through the training perturbations and through the hand-drawn-like route. What
tells them apart is plain to see: seen from the side, the hanging hands come out in front of the
thighs, and they move the framed body's box.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.masks import LATERAL_LAYOUTS, MASK_PX

LAYOUT_FORMAT = 1  #: version of the reader's file (``layout.npz``)
CELL_PX = 4  #: side of the cells the framed input is averaged over
FEATURES = (MASK_PX // CELL_PX) ** 2


def layout_features(framed: np.ndarray) -> np.ndarray:
    """Framed lateral input(s) (..., 128, 128) coverage -> (..., 1024) float32: the coverage of each
    4x4-pixel cell."""
    x = np.asarray(framed, np.float32)
    if x.shape[-2:] != (MASK_PX, MASK_PX):
        raise ValueError(f"a framed input is {MASK_PX}x{MASK_PX}, got {x.shape[-2:]}")
    n = MASK_PX // CELL_PX
    return x.reshape(*x.shape[:-2], n, CELL_PX, n, CELL_PX).mean(axis=(-3, -1)).reshape(*x.shape[:-2], FEATURES)


@dataclass(frozen=True)
class LayoutReader:
    """Reads a framed lateral input's layout.

    Attributes
    ----------
    layouts : the two layouts, ``(negative, positive)``: the probability is the second one's
    weights, bias : the logistic regression over the standardized features
    shift, scale : the standardization ((features - shift) / scale)
    """

    layouts: tuple[str, str]
    weights: np.ndarray
    bias: float
    shift: np.ndarray
    scale: np.ndarray

    @classmethod
    def load(cls, path: str | os.PathLike) -> "LayoutReader":
        """A reader from its ``.npz`` (``python -m training layout``); a clear error if it is not one."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as f:
                data = {k: f[k] for k in f.files}
        except FileNotFoundError:
            raise ShapeMaskError(f"layout reader not found: {path}") from None
        except Exception as exc:  # (np.load raises many kinds on a damaged file)
            raise ShapeMaskError(f"cannot read the layout reader {path}: the file is corrupt or not one "
                                 f"({type(exc).__name__}); restore it from the release or run "
                                 "`python -m training layout`") from exc
        try:
            fmt = int(data["format"])
            layouts = tuple(str(s) for s in data["layouts"])
            reader = cls(layouts, np.asarray(data["weights"], np.float32), float(data["bias"]),
                         np.asarray(data["shift"], np.float32), np.asarray(data["scale"], np.float32))
        except (KeyError, TypeError, ValueError) as exc:
            raise ShapeMaskError(f"{path} is not a layout reader ({type(exc).__name__}: {exc})") from None
        ok = (fmt == LAYOUT_FORMAT and len(layouts) == 2 and set(layouts) <= set(LATERAL_LAYOUTS)
              and layouts[0] != layouts[1]
              and all(a.shape == (FEATURES,) for a in (reader.weights, reader.shift, reader.scale))
              and all(np.isfinite(a).all() for a in (reader.weights, reader.shift, reader.scale))
              and np.isfinite(reader.bias) and (reader.scale > 0).all())
        if not ok:
            raise ShapeMaskError(f"{path} is not a layout reader of format {LAYOUT_FORMAT} over {FEATURES} "
                                 f"cells and the layouts {', '.join(LATERAL_LAYOUTS)}")
        return reader

    def save(self, path: str | os.PathLike, **extra) -> None:
        """Write the reader (``extra``: more arrays to keep beside it, e.g. its test accuracy)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, format=LAYOUT_FORMAT, layouts=np.array(self.layouts), weights=self.weights,
                 bias=np.float32(self.bias), shift=self.shift, scale=self.scale, **extra)
        tmp.replace(path)

    def probability(self, framed: np.ndarray) -> np.ndarray | float:
        """The probability that framed input(s) (..., 128, 128) show the second layout."""
        z = (layout_features(framed) - self.shift) / self.scale
        logit = np.clip(z @ self.weights + self.bias, -50.0, 50.0)
        p = 1.0 / (1.0 + np.exp(-logit))
        return float(p) if np.ndim(p) == 0 else p

    def layout(self, framed: np.ndarray) -> str:
        """The layout one framed lateral input (128, 128) shows."""
        return self.layouts[int(self.probability(framed) > 0.5)]
