"""The painting model: a binary mask with a brush, an eraser and undo by stroke. No Qt.

A :class:`MaskDocument` is what a canvas shows and edits; the canvas calls
one method per user action and redraws when :attr:`MaskDocument.events`
says something changed (napari's labels layer does the same). A stroke is
one undo step::

    doc.begin_stroke()
    doc.stroke_to(row, col)      # as the pointer moves; paints a capsule from the last point
    doc.commit_stroke()          # one undo step (nothing if no pixel changed)

Coordinates are continuous pixel units: pixel ``(i, j)`` covers
``[i, i+1) x [j, j+1)``, so its centre is ``(i + 0.5, j + 0.5)``; a pixel is
painted when its centre lies within ``radius_px`` of the stroke, and the pixel
under the pointer always is (the smallest brush at a pixel's corner reaches no
centre).

:class:`EditHistory` gives several documents (a subject's two views) one
undo order, so that Ctrl+Z undoes the last stroke wherever it was.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections import deque
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

DEFAULT_SHAPE = (256, 256)  #: document size; finer than the 128 px network input, framed by core anyway
MIN_RADIUS_PX = 0.5
MAX_RADIUS_PX = 64.0
DEFAULT_UNDO_STEPS = 200
TOOLS = ("brush", "eraser")

#: What :class:`DocumentChange` kinds mean. "paint" is a change inside a stroke
#: (not yet an undo step); "stroke", "clear", "replace" are new undo steps;
#: "undo", "redo" move in the history; "settings" changed the brush, not the mask.
STEP_KINDS = ("stroke", "clear", "replace")
MASK_KINDS = ("paint", "stroke", "clear", "replace", "undo", "redo", "cancel")


class Event:
    """A minimal observable: callbacks registered with :meth:`connect` get each emitted payload."""

    def __init__(self) -> None:
        self._callbacks: list[Callable] = []

    def connect(self, callback: Callable) -> Callable:
        if callback not in self._callbacks:
            self._callbacks.append(callback)
        return callback

    def disconnect(self, callback: Callable | None = None) -> None:
        """Remove one callback (all of them when None); unknown callbacks are ignored."""
        if callback is None:
            self._callbacks.clear()
        elif callback in self._callbacks:
            self._callbacks.remove(callback)

    def emit(self, payload) -> None:
        for cb in list(self._callbacks):
            cb(payload)


@dataclass(frozen=True)
class DocumentChange:
    """Payload of ``MaskDocument.events.changed``.

    Attributes
    ----------
    document : the document that changed
    kind : one of :data:`MASK_KINDS` or "settings"
    bbox : (r0, r1, c0, c1) half-open region of pixels that may have changed, None for all
    """

    document: "MaskDocument"
    kind: str
    bbox: tuple[int, int, int, int] | None = None

    @property
    def mask_changed(self) -> bool:
        return self.kind in MASK_KINDS

    @property
    def is_step(self) -> bool:
        """A new undo step (a finished stroke, a clear, a replaced mask)."""
        return self.kind in STEP_KINDS


class _Events:
    def __init__(self) -> None:
        self.changed = Event()


@dataclass
class _Patch:
    r0: int
    r1: int
    c0: int
    c1: int
    before: np.ndarray
    after: np.ndarray

    @property
    def bbox(self) -> tuple[int, int, int, int]:
        return self.r0, self.r1, self.c0, self.c1


class MaskDocument:
    """A bool mask painted by strokes, with undo/redo per stroke.

    Parameters
    ----------
    shape : (H, W) of the mask
    view : "front" or "lateral" (mirror painting applies to the frontal view only)
    max_undo : undo steps kept (the oldest are dropped)

    Attributes
    ----------
    events.changed : emits a :class:`DocumentChange` after every change
    version : increases with every change of the mask (use it to tell stale results)
    """

    def __init__(self, shape: tuple[int, int] = DEFAULT_SHAPE, view: str = "front",
                 max_undo: int = DEFAULT_UNDO_STEPS):
        if view not in ("front", "lateral"):
            raise ValueError(f"view must be 'front' or 'lateral', not {view!r}")
        if len(shape) != 2 or min(shape) < 8:
            raise ValueError(f"bad document shape {shape}")
        self.view = view
        self._mask = np.zeros(tuple(int(s) for s in shape), bool)
        self._undo: deque[_Patch] = deque(maxlen=max(1, int(max_undo)))
        self._redo: list[_Patch] = []
        self._stroke_start: np.ndarray | None = None
        self._stroke_bbox: list[int] | None = None
        self._last: tuple[float, float] | None = None
        self._stroke_end: tuple[float, float] | None = None  # where the last stroke ended (Shift+click starts there)
        self._radius_px = 6.0
        self._tool = "brush"
        self._mirror = False
        self.version = 0
        self._digest: tuple[int, bytes] | None = None  # (version, digest): see digest
        self._source_notes: tuple[int, tuple[str, ...]] = (0, ())  # (version, notes): see source_notes
        self.events = _Events()
        r, c = np.mgrid[0:shape[0], 0:shape[1]]
        # Pixel centres, shared by every stamp (sliced to the stroke's box).
        self._rows = r.astype(np.float32) + 0.5
        self._cols = c.astype(np.float32) + 0.5

    # ------------------------------------------------------------ state
    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool, read-only view (use :meth:`snapshot` for a copy)."""
        v = self._mask.view()
        v.flags.writeable = False
        return v

    @property
    def shape(self) -> tuple[int, int]:
        return self._mask.shape

    def snapshot(self) -> np.ndarray:
        """A copy of the mask."""
        return self._mask.copy()

    @property
    def is_empty(self) -> bool:
        return not self._mask.any()

    def digest(self) -> bytes:
        """A digest of the mask's pixels (the same mask, the same digest, whatever undo or redo made it); kept
        for the version it was taken at."""
        cached = self._digest
        if cached is None or cached[0] != self.version:
            h = hashlib.blake2b(np.packbits(self._mask).tobytes(), digest_size=16)
            h.update(repr(self._mask.shape).encode())
            cached = self._digest = (self.version, h.digest())
        return cached[1]

    @property
    def source_notes(self) -> tuple[str, ...]:
        """What was said of the mask as it came (a file whose body ran into its edge), until it is changed."""
        version, notes = self._source_notes
        return notes if version == self.version else ()

    def note_source(self, notes) -> None:
        """Attach ``notes`` to the mask as it is now (:attr:`source_notes`)."""
        self._source_notes = (self.version, tuple(notes))

    @property
    def in_stroke(self) -> bool:
        return self._stroke_start is not None

    @property
    def can_undo(self) -> bool:
        return bool(self._undo) and not self.in_stroke

    @property
    def can_redo(self) -> bool:
        return bool(self._redo) and not self.in_stroke

    @property
    def undo_depth(self) -> int:
        return len(self._undo)

    @property
    def undo_limit(self) -> int:
        """How many steps this document keeps to undo (the oldest goes past it)."""
        return self._undo.maxlen

    # ---------------------------------------------------------- settings
    @property
    def radius_px(self) -> float:
        return self._radius_px

    @radius_px.setter
    def radius_px(self, value: float) -> None:
        if not np.isfinite(value):
            return  # (a NaN from a foreign session file would break every dab)
        value = float(np.clip(value, MIN_RADIUS_PX, MAX_RADIUS_PX))
        if value != self._radius_px:
            self._radius_px = value
            self._emit("settings")

    @property
    def tool(self) -> str:
        return self._tool

    @tool.setter
    def tool(self, value: str) -> None:
        if value not in TOOLS:
            raise ValueError(f"tool must be one of {TOOLS}, not {value!r}")
        if value != self._tool:
            self._tool = value
            self._emit("settings")

    @property
    def mirror(self) -> bool:
        """Paint the left/right mirror image too (frontal view only)."""
        return self._mirror and self.view == "front"

    @mirror.setter
    def mirror(self, value: bool) -> None:
        if bool(value) != self._mirror:
            self._mirror = bool(value)
            self._emit("settings")

    # ------------------------------------------------------------ strokes
    def begin_stroke(self, from_last_end: bool = False) -> None:
        """Start a stroke (commits one in progress first).

        ``from_last_end``: the stroke starts where the last one ended, so that its first point draws a straight
        line from there (Shift+click in paint programs); a dab, as usual, before the first stroke.
        """
        if self.in_stroke:
            self.commit_stroke()
        self._stroke_start = self._mask.copy()
        self._stroke_bbox = None
        self._last = self._stroke_end if from_last_end else None

    def stroke_to(self, row: float, col: float, erase: bool | None = None) -> None:
        """Paint from the stroke's last point to ``(row, col)`` (a disc at the first point).

        ``erase`` overrides the tool for this call (e.g. the right mouse button).
        Starts a stroke if none is in progress.
        """
        if not self.in_stroke:
            self.begin_stroke()
        value = (self._tool == "brush") if erase is None else not erase
        start = self._last if self._last is not None else (row, col)
        self._last = (float(row), float(col))
        boxes = [self._stamp(start, self._last, value)]
        if self.mirror:
            w = self._mask.shape[1]
            boxes.append(self._stamp((start[0], w - start[1]), (row, w - col), value))
        boxes = [b for b in boxes if b is not None]
        if not boxes:
            return
        box = _union(boxes)
        self._stroke_bbox = box if self._stroke_bbox is None else _union([self._stroke_bbox, box])
        self.version += 1
        self._emit("paint", tuple(box))

    def commit_stroke(self) -> bool:
        """End the stroke; record one undo step if any pixel changed. Returns whether one was."""
        if not self.in_stroke:
            return False
        start, box = self._stroke_start, self._stroke_bbox
        self._stroke_start = self._stroke_bbox = None
        self._stroke_end = self._last or self._stroke_end
        self._last = None
        if box is None:
            return False
        patch = self._patch(start, box)
        if patch is None:  # the stroke undid its own changes: no step
            return False
        self._push(patch)
        self._emit("stroke", patch.bbox)
        return True

    def cancel_stroke(self) -> None:
        """Abandon the stroke in progress, restoring the mask as it was."""
        if not self.in_stroke:
            return
        self._mask[:] = self._stroke_start
        box = self._stroke_bbox
        self._stroke_start = self._stroke_bbox = None
        self._last = None
        if box is not None:
            self.version += 1
            self._emit("cancel", tuple(box))

    def paint_stroke(self, points, erase: bool | None = None) -> bool:
        """One whole stroke through ``points`` [(row, col), ...]; returns whether it changed the mask."""
        self.begin_stroke()
        for r, c in points:
            self.stroke_to(r, c, erase=erase)
        return self.commit_stroke()

    # ------------------------------------------------------- whole-mask edits
    def clear(self) -> bool:
        """Erase everything (one undo step)."""
        return self.set_mask(np.zeros_like(self._mask), kind="clear")

    def set_mask(self, mask: np.ndarray, kind: str = "replace") -> bool:
        """Replace the mask (one undo step). A mask of another size is resampled to the document's.

        Parameters
        ----------
        mask : (h, w) bool, or float coverage thresholded at 0.5
        """
        if self.in_stroke:
            self.commit_stroke()
        new = resample_mask(mask, self._mask.shape)
        before = self._mask.copy()
        self._mask[:] = new
        patch = self._patch(before, [0, new.shape[0], 0, new.shape[1]])
        if patch is None:
            return False
        self._push(patch)
        self._emit(kind, patch.bbox)
        return True

    # ------------------------------------------------------------ history
    def undo(self) -> bool:
        if not self.can_undo:
            return False
        p = self._undo.pop()
        self._mask[p.r0:p.r1, p.c0:p.c1] = p.before
        self._redo.append(p)
        self.version += 1
        self._emit("undo", p.bbox)
        return True

    def redo(self) -> bool:
        if not self.can_redo:
            return False
        p = self._redo.pop()
        self._mask[p.r0:p.r1, p.c0:p.c1] = p.after
        self._undo.append(p)
        self.version += 1
        self._emit("redo", p.bbox)
        return True

    def clear_redo(self) -> None:
        self._redo.clear()

    # ------------------------------------------------------------ helpers
    def _emit(self, kind: str, bbox=None) -> None:
        self.events.changed.emit(DocumentChange(self, kind, bbox))

    def _push(self, patch: _Patch) -> None:
        self._undo.append(patch)
        self._redo.clear()
        self.version += 1

    def _patch(self, before: np.ndarray, box) -> _Patch | None:
        r0, r1, c0, c1 = box
        b = before[r0:r1, c0:c1]
        a = self._mask[r0:r1, c0:c1]
        diff = b != a
        if not diff.any():
            return None
        rows = np.flatnonzero(diff.any(axis=1))
        cols = np.flatnonzero(diff.any(axis=0))
        r0, r1 = r0 + rows[0], r0 + rows[-1] + 1
        c0, c1 = c0 + cols[0], c0 + cols[-1] + 1
        return _Patch(int(r0), int(r1), int(c0), int(c1),
                      before[r0:r1, c0:c1].copy(), self._mask[r0:r1, c0:c1].copy())

    def _stamp(self, p0, p1, value: bool):
        """Set pixels within radius of the segment p0-p1; returns the (clipped) box touched, or None."""
        h, w = self._mask.shape
        rad = self._radius_px
        r0 = max(int(np.floor(min(p0[0], p1[0]) - rad)), 0)
        r1 = min(int(np.ceil(max(p0[0], p1[0]) + rad)) + 1, h)
        c0 = max(int(np.floor(min(p0[1], p1[1]) - rad)), 0)
        c1 = min(int(np.ceil(max(p0[1], p1[1]) + rad)) + 1, w)
        if r0 >= r1 or c0 >= c1:
            return None
        py = self._rows[r0:r1, c0:c1] - np.float32(p0[0])
        px = self._cols[r0:r1, c0:c1] - np.float32(p0[1])
        dy, dx = np.float32(p1[0] - p0[0]), np.float32(p1[1] - p0[1])
        seg2 = dy * dy + dx * dx
        if seg2 > 0:
            t = np.clip((py * dy + px * dx) / seg2, 0.0, 1.0)
            py = py - t * dy
            px = px - t * dx
        inside = py * py + px * px <= np.float32(rad * rad)
        # The pixel under the pointer is always touched (a small brush at a pixel's corner reaches no centre).
        for r, c in (p0, p1):
            i, j = int(np.floor(r)) - r0, int(np.floor(c)) - c0
            if 0 <= i < inside.shape[0] and 0 <= j < inside.shape[1]:
                inside[i, j] = True
        region = self._mask[r0:r1, c0:c1]
        if not (region[inside] != value).any():  # nothing new under the brush
            return None
        region[inside] = value
        return [r0, r1, c0, c1]


def _union(boxes) -> list[int]:
    return [min(b[0] for b in boxes), max(b[1] for b in boxes), min(b[2] for b in boxes), max(b[3] for b in boxes)]


def resample_mask(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A bool or coverage mask of any size -> (H, W) bool of ``shape``, threshold 0.5.

    A mask of another aspect ratio is scaled uniformly to fit and centred
    (never stretched); area resampling when shrinking, linear when enlarging.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"a mask must be 2D, got shape {m.shape}")
    h, w = (int(s) for s in shape)
    if m.shape == (h, w):
        return (m > 0.5) if m.dtype != bool else m.copy()
    src = m.astype(np.float32)
    scale = min(h / m.shape[0], w / m.shape[1])
    nh, nw = max(1, int(round(m.shape[0] * scale))), max(1, int(round(m.shape[1] * scale)))
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    small = cv2.resize(src, (nw, nh), interpolation=interp)
    out = np.zeros((h, w), bool)
    top, left = (h - nh) // 2, (w - nw) // 2
    out[top:top + nh, left:left + nw] = small > 0.5
    return out


class EditHistory:
    """One undo order over several documents: undo/redo the most recent step wherever it was.

    Records every new step (stroke, clear, replace) of the documents it
    watches; :meth:`undo` undoes the latest one that can still be undone.
    Edits made inside :meth:`step` (both views replaced by a session, a scan,
    the mean body, "Clear both") are one step: one undo takes them all back.
    """

    def __init__(self, documents, max_steps: int | None = None):
        self.documents = list(documents)
        # each entry: the documents one step changed, in the order it changed them. By default as many as the
        # documents keep: then every step kept here is whole in each of its documents (a step of both views
        # kept here while one view had dropped its half would undo the other view alone).
        if max_steps is None:
            max_steps = min((d.undo_limit for d in self.documents), default=DEFAULT_UNDO_STEPS)
        self._done: deque[tuple[MaskDocument, ...]] = deque(maxlen=max_steps)
        self._undone: list[tuple[MaskDocument, ...]] = []
        self._group: list[MaskDocument] | None = None
        for d in self.documents:
            d.events.changed.connect(self._on_change)

    def detach(self) -> None:
        for d in self.documents:
            d.events.changed.disconnect(self._on_change)

    @contextlib.contextmanager
    def step(self):
        """The documents' steps inside the block are one undo step (a block inside another is part of it)."""
        if self._group is not None:
            yield
            return
        self._group = []
        try:
            yield
        finally:
            group, self._group = tuple(self._group), None
            if group:
                self._done.append(group)

    def _on_change(self, ev: DocumentChange) -> None:
        if ev.is_step:
            if self._group is not None:
                self._group.append(ev.document)
            else:
                self._done.append((ev.document,))
            self._undone.clear()
            for d in self.documents:
                d.clear_redo()

    @property
    def can_undo(self) -> bool:
        return any(d.can_undo for g in self._done for d in g)

    @property
    def can_redo(self) -> bool:
        return any(d.can_redo for g in self._undone for d in g)

    @property
    def in_stroke(self) -> bool:
        """A stroke is in progress on one of the documents (undo and redo wait for its end)."""
        return any(d.in_stroke for d in self.documents)

    def undo(self) -> MaskDocument | None:
        """Undo the latest step; returns the (first) document it changed (None if nothing to undo).

        Nothing happens while a stroke is in progress: its document cannot undo then,
        and skipping it would lose that document's steps from the history.
        """
        if self.in_stroke:
            return None
        while self._done:
            undone = tuple(d for d in reversed(self._done.pop()) if d.undo())[::-1]
            if undone:
                self._undone.append(undone)
                return undone[0]
        return None

    def redo(self) -> MaskDocument | None:
        """Redo the latest undone step (None if there is none, or while a stroke is in progress)."""
        if self.in_stroke:
            return None
        while self._undone:
            redone = tuple(d for d in self._undone.pop() if d.redo())
            if redone:
                self._done.append(redone)
                return redone[0]
        return None
