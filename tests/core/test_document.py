"""MaskDocument and EditHistory, without Qt: painting, mirror, undo/redo by stroke, events."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from shapemask_studio.app.document import EditHistory, MaskDocument, resample_mask


def test_models_import_without_qt():
    # The painting model and the overlay geometry are plain Python: importing them loads no Qt.
    code = ("import sys, shapemask_studio.app.document, shapemask_studio.app.overlays; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('PySide6', 'pyvista', 'pyvistaqt')]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_disc_and_capsule():
    d = MaskDocument((64, 64))
    d.radius_px = 3
    assert d.paint_stroke([(32, 32)])
    m = d.mask
    # Pixels whose centres lie within 3 px of (32, 32): centres at i + 0.5.
    rr, cc = np.mgrid[0:64, 0:64] + 0.5
    assert np.array_equal(m, (rr - 32) ** 2 + (cc - 32) ** 2 <= 9)
    d.paint_stroke([(10, 5), (10, 50)])
    assert d.mask[10, 5:50].all() and not d.mask[20, 20]


def test_stroke_is_one_undo_step_and_redo():
    d = MaskDocument((64, 64))
    d.begin_stroke()
    for c in range(5, 40, 3):
        d.stroke_to(20, c)
    assert d.in_stroke and not d.can_undo
    assert d.commit_stroke()
    after = d.snapshot()
    assert d.undo_depth == 1
    assert d.undo() and d.is_empty
    assert d.redo() and np.array_equal(d.mask, after)
    assert not d.redo()


def test_eraser_and_erase_override():
    d = MaskDocument((64, 64))
    d.radius_px = 10
    d.paint_stroke([(32, 32)])
    d.tool = "eraser"
    d.radius_px = 2
    d.paint_stroke([(32, 32)])
    assert not d.mask[32, 32] and d.mask[32, 38]
    d.tool = "brush"
    d.paint_stroke([(32, 38)], erase=True)
    assert not d.mask[32, 38]


def test_mirror_on_front_only():
    f = MaskDocument((64, 64), "front")
    f.mirror = True
    f.paint_stroke([(10, 10), (30, 12)])
    assert np.array_equal(f.mask, f.mask[:, ::-1])
    lat = MaskDocument((64, 64), "lateral")
    lat.mirror = True
    lat.paint_stroke([(10, 10)])
    assert not lat.mask[10, 53]


def test_hundred_undo_steps():
    d = MaskDocument((128, 128))
    d.radius_px = 1
    states = [d.snapshot()]
    for i in range(120):
        d.paint_stroke([(i % 128, (7 * i) % 128)])
        states.append(d.snapshot())
    for i in range(120, 0, -1):
        assert np.array_equal(d.mask, states[i])
        assert d.undo()
    assert d.is_empty and not d.undo()


def test_undo_limit():
    d = MaskDocument((32, 32), max_undo=3)
    for c in range(5):
        d.paint_stroke([(5, 5 + 5 * c)])
    assert d.undo_depth == 3


def test_clear_and_set_mask_are_undoable():
    d = MaskDocument((64, 64))
    d.paint_stroke([(20, 20)])
    painted = d.snapshot()
    assert d.clear() and d.is_empty
    assert d.undo() and np.array_equal(d.mask, painted)
    big = np.zeros((256, 256), bool)
    big[64:192, 96:160] = True
    assert d.set_mask(big)
    assert d.mask.shape == (64, 64) and d.mask[32, 32] and not d.mask[5, 5]
    assert not d.set_mask(d.snapshot())  # no change, no step


def test_events_and_versions():
    d = MaskDocument((64, 64))
    seen = []
    d.events.changed.connect(lambda ev: seen.append((ev.kind, ev.bbox)))
    v0 = d.version
    d.begin_stroke()
    d.stroke_to(10, 10)
    d.stroke_to(10, 20)
    d.commit_stroke()
    kinds = [k for k, _ in seen]
    assert kinds == ["paint", "paint", "stroke"]
    r0, r1, c0, c1 = seen[-1][1]
    assert r0 <= 10 < r1 and c0 <= 10 and c1 > 20
    assert d.version > v0
    d.undo()
    assert seen[-1][0] == "undo"
    d.radius_px = 9
    assert seen[-1][0] == "settings"


def test_cancel_and_noop_strokes():
    d = MaskDocument((64, 64))
    d.paint_stroke([(30, 30)])
    before = d.snapshot()
    d.begin_stroke()
    d.stroke_to(5, 5)
    d.cancel_stroke()
    assert np.array_equal(d.mask, before) and d.undo_depth == 1
    assert not d.paint_stroke([(30, 30)])  # painting over painted pixels: no step
    assert d.undo_depth == 1


def test_read_only_mask():
    d = MaskDocument((32, 32))
    with pytest.raises(ValueError):
        d.mask[0, 0] = True


def test_edit_history_orders_documents():
    f, lat = MaskDocument((32, 32), "front"), MaskDocument((32, 32), "lateral")
    h = EditHistory([f, lat])
    f.paint_stroke([(5, 5)])
    lat.paint_stroke([(10, 10)])
    f.paint_stroke([(20, 20)])
    assert h.undo() is f and f.mask[5, 5] and not f.mask[20, 20]
    assert h.undo() is lat and lat.is_empty
    assert h.redo() is lat and lat.mask[10, 10]
    lat.paint_stroke([(25, 25)])  # a new step drops the redo list
    assert not h.can_redo and h.redo() is None
    assert h.undo() is lat and h.undo() is lat and h.undo() is f and h.undo() is None


def test_undo_during_a_stroke_waits_and_keeps_the_history():
    f, lat = MaskDocument((32, 32), "front"), MaskDocument((32, 32), "lateral")
    h = EditHistory([f, lat])
    f.paint_stroke([(5, 5)])
    lat.paint_stroke([(10, 10)])
    f.paint_stroke([(20, 20)])
    lat.begin_stroke()  # the mouse is down on the lateral canvas
    lat.stroke_to(25, 25)
    assert h.undo() is None and h.redo() is None  # Ctrl+Z mid-drag: nothing happens ...
    assert f.mask[20, 20] and lat.mask[25, 25]
    lat.commit_stroke()
    # ... and no step was lost: the new stroke, then every earlier one, undo in order.
    assert h.undo() is lat and not lat.mask[25, 25] and lat.mask[10, 10]
    assert h.undo() is f and not f.mask[20, 20]
    assert h.undo() is lat and lat.is_empty
    assert h.undo() is f and f.is_empty and h.undo() is None


def test_edits_made_in_one_history_step_undo_and_redo_together():
    """Both views replaced at once (a session, a scan, the mean body, Clear both) are one undo step;
    a step inside another is part of it, and an empty block records nothing."""
    f, lat = MaskDocument((32, 32), "front"), MaskDocument((32, 32), "lateral")
    h = EditHistory([f, lat])
    f.paint_stroke([(5, 5)])
    full = np.ones((32, 32), bool)
    with h.step():
        f.set_mask(full)
        with h.step():
            lat.set_mask(full)
    with h.step():
        pass
    assert f.mask.all() and lat.mask.all()
    assert h.undo() is f and lat.is_empty and f.mask[5, 5] and not f.mask[20, 20], "one undo, both views"
    assert h.redo() is f and f.mask.all() and lat.mask.all()
    assert h.undo() is f and h.undo() is f and f.is_empty and lat.is_empty and h.undo() is None
    with h.step():  # a view that does not change adds nothing to the step
        lat.set_mask(np.zeros((32, 32), bool))
        f.set_mask(full)
    assert h.undo() is f and f.is_empty and not h.can_undo


def test_a_step_of_both_views_is_undone_whole_or_not_at_all():
    """The history keeps as many steps as its documents do: once one view has dropped its half of a step of
    both (a session opened, then many strokes on one view), the step is gone from the history too, and an
    undo does not take the other view back alone."""
    f, lat = MaskDocument((32, 32), "front", max_undo=3), MaskDocument((32, 32), "lateral", max_undo=3)
    h = EditHistory([f, lat])
    full = np.ones((32, 32), bool)
    with h.step():
        f.set_mask(full)
        lat.set_mask(full)
    for r in (5, 10, 15):
        f.paint_stroke([(r, r)], erase=True)
    for _ in range(3):
        assert h.undo() is f
    assert f.mask.all() and lat.mask.all()
    assert h.undo() is None and lat.mask.all(), "the lateral view is not taken back without the frontal one"


def test_resample_mask():
    m = np.zeros((100, 50), bool)
    m[10:90, 10:40] = True
    r = resample_mask(m, (200, 100))
    assert r.shape == (200, 100) and r[100, 50] and not r[5, 5]
    assert resample_mask(m.astype(np.float32), (100, 50)).dtype == bool
    # Another aspect ratio: fitted and centred, not stretched.
    sq = resample_mask(m, (100, 100))
    cols = np.flatnonzero(sq.any(axis=0))
    rows = np.flatnonzero(sq.any(axis=1))
    assert rows[-1] - rows[0] + 1 == 80 and cols[-1] - cols[0] + 1 == 30
    assert abs((cols[0] + cols[-1]) / 2 - 49.5) <= 1
