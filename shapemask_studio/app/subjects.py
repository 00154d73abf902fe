"""A subject (A or B): its two mask documents, their shared undo history, and what was last shown."""

from __future__ import annotations

from dataclasses import dataclass

from shapemask_studio.app.document import DEFAULT_SHAPE, EditHistory, MaskDocument
from shapemask_studio.app.workers import Extras, LiveResult
from shapemask_studio.core.export import DEFAULT_HEIGHT_CM

SUBJECTS = ("A", "B")
VIEWS = ("front", "lateral")


@dataclass
class Subject:
    """One subject's masks and what was last shown for them (no Qt)."""

    name: str
    docs: dict
    history: EditHistory
    shown: LiveResult | None = None
    shown_id: int = 0
    extras: Extras | None = None
    extras_id: int = 0
    extras_error: str = ""  #: why the extras of body ``extras_id`` could not be made (``extras`` is None then)
    latest_id: int = 0
    min_valid_id: int = 0
    error: str = ""
    check_fit: bool = False  #: a mask came from a file: a poor fit of its body is looked into (a mirrored file)
    #: the person's stature: their body's measurements and exports are at it (two people of two heights)
    height_cm: float = DEFAULT_HEIGHT_CM

    @classmethod
    def create(cls, name: str, shape=DEFAULT_SHAPE) -> "Subject":
        docs = {v: MaskDocument(shape, v) for v in VIEWS}
        return cls(name, docs, EditHistory(docs.values()))

    def drawn(self) -> dict:
        """{view: (H, W) bool copy} of the views that have anything drawn."""
        return {v: d.snapshot() for v, d in self.docs.items() if not d.is_empty}

    def is_empty(self) -> bool:
        return all(d.is_empty for d in self.docs.values())

    def versions(self) -> tuple:
        return tuple(self.docs[v].version for v in VIEWS)

    def body_is_current(self) -> bool:
        """The body shown is of these masks and answers the latest request (a body asked for since, for
        another net, lateral layout, scan or session, makes it an older one), and that request did not fail."""
        return (self.shown is not None and self.shown.versions == self.versions() and not self.error
                and self.shown_id >= self.latest_id)
