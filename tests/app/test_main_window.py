"""The app with real widgets: painting, live reconstruction, undo, swap, scan import, export, sessions, errors."""

from __future__ import annotations

import io
import json
import zipfile

import cv2
import numpy as np
import pytest
from PySide6.QtCore import Qt
from scipy import ndimage

from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.refine import RefineConfig

from .conftest import SETTLE_TIMEOUT_MS, body_masks, drag, draw_body, wait_settled

N_VERTICES = 13718


def mesh_points(window) -> np.ndarray:
    return np.array(window.body_view.body.mesh.points, copy=True)


def start_from_mean(qtbot, window):
    qtbot.waitUntil(lambda: window.space_info is not None, timeout=SETTLE_TIMEOUT_MS)
    window.start_from_mean()
    wait_settled(qtbot, window)


def qtbot_stroke(qtbot, canvas, points):
    """A stroke made of qtbot mouse events (press, moves, release) through document (row, col) points."""
    pos = [canvas.to_widget(r, c).toPoint() for r, c in points]
    qtbot.mousePress(canvas, Qt.MouseButton.LeftButton, pos=pos[0])
    for p in pos[1:]:
        qtbot.mouseMove(canvas, p)
    qtbot.mouseRelease(canvas, Qt.MouseButton.LeftButton, pos=pos[-1])


def press_on(canvas, rc, button=Qt.MouseButton.LeftButton):
    """A mouse press on ``canvas`` at document (row, col) ``rc``, sent straight to it."""
    from PySide6.QtCore import QEvent, QPointF
    from PySide6.QtGui import QMouseEvent
    from PySide6.QtWidgets import QApplication

    p = canvas.to_widget(*rc)
    QApplication.sendEvent(canvas, QMouseEvent(QEvent.Type.MouseButtonPress, QPointF(p),
                                               QPointF(canvas.mapToGlobal(p.toPoint())), button, button,
                                               Qt.KeyboardModifier.NoModifier))


# ------------------------------------------------------------------ painting
def test_a_message_box_mid_stroke_ends_the_stroke(qtbot, window):
    """A box that opens while the button is held (the networks failed to load, an import failed) takes the
    release: the stroke ends when the box opens, and the brush does not paint on with no button held."""
    from PySide6.QtCore import QEvent, QPointF
    from PySide6.QtGui import QMouseEvent
    from PySide6.QtWidgets import QApplication

    canvas, doc = window.canvases["front"], window.document("front")

    def send(kind, rc, button, buttons):
        p = canvas.to_widget(*rc)
        QApplication.sendEvent(canvas, QMouseEvent(kind, QPointF(p), QPointF(canvas.mapToGlobal(p.toPoint())),
                                                   button, buttons, Qt.KeyboardModifier.NoModifier))

    left, none = Qt.MouseButton.LeftButton, Qt.MouseButton.NoButton
    send(QEvent.Type.MouseButtonPress, (100, 100), left, left)
    assert canvas.painting and doc.in_stroke
    assert window.worker.brush_down.is_set(), "the worker knows a stroke is being drawn (one thread for bodies)"
    window.show_error("the networks could not be loaded", "Test")
    assert not canvas.painting and not doc.in_stroke, "the stroke ended as the box opened"
    assert not window.worker.brush_down.is_set()
    painted = doc.mask.copy()
    send(QEvent.Type.MouseMove, (100, 160), none, none)
    assert np.array_equal(doc.mask, painted), "no painting without a button"
    assert doc.can_undo, "the stroke was committed: it can be undone"

    send(QEvent.Type.MouseButtonPress, (150, 100), left, left)  # a release lost some other way
    send(QEvent.Type.MouseMove, (150, 130), none, none)
    assert not canvas.painting and not doc.in_stroke
    send(QEvent.Type.MouseMove, (150, 180), none, none)
    assert not doc.mask[150, 170:190].any()


def test_a_background_jobs_error_box_waits_for_the_stroke_to_end(qtbot, window, tmp_path):
    """A job that fails while the button is held (a mask image that does not read) says so on the status bar at
    once and opens its box at the release: the box ended the stroke mid-drag, and the rest of the drag was lost."""
    from PySide6.QtCore import QEvent, QPointF
    from PySide6.QtGui import QMouseEvent
    from PySide6.QtWidgets import QApplication

    canvas, doc = window.canvases["front"], window.document("front")
    bad = tmp_path / "x.png"
    bad.write_bytes(b"\x89PNG garbage")

    def send(kind, rc, button, buttons):
        p = canvas.to_widget(*rc)
        QApplication.sendEvent(canvas, QMouseEvent(kind, QPointF(p), QPointF(canvas.mapToGlobal(p.toPoint())),
                                                   button, buttons, Qt.KeyboardModifier.NoModifier))

    left = Qt.MouseButton.LeftButton
    n = len(window.errors)
    said = []
    window.statusBar().messageChanged.connect(said.append)
    send(QEvent.Type.MouseButtonPress, (40, 60), left, left)
    window.load_mask_image("lateral", str(bad))
    qtbot.waitUntil(lambda: len(window.errors) > n, timeout=SETTLE_TIMEOUT_MS)
    assert canvas.painting and doc.in_stroke and not window._boxes, "no box mid-drag"
    assert any("decode" in m for m in said), "the status bar said it at once"
    send(QEvent.Type.MouseMove, (200, 60), left, left)
    send(QEvent.Type.MouseButtonRelease, (200, 60), left, Qt.MouseButton.NoButton)
    assert doc.mask[40:200, 60].all() and doc.undo_depth == 1, "the whole drag is one stroke"
    assert len(window._boxes) == 1 and window._boxes[0].isVisible(), "the box opened at the release"
    assert "decode" in window._boxes[0].text()
    window._boxes[0].close()


def test_a_window_taking_the_focus_mid_stroke_ends_the_stroke(qtbot, window):
    """Another window that comes up mid-drag takes the release: the stroke ends as the window loses the focus,
    not at the next mouse move over the canvas, so what waits for the stroke's end comes in then."""
    from PySide6.QtWidgets import QWidget

    window.activateWindow()
    qtbot.waitUntil(window.isActiveWindow, timeout=SETTLE_TIMEOUT_MS)
    canvas, doc = window.canvases["front"], window.document("front")
    press_on(canvas, (60, 60))
    assert canvas.painting and doc.in_stroke
    waiting = []
    window._after_stroke.append(lambda: waiting.append(doc.in_stroke))
    other = QWidget()
    qtbot.addWidget(other)
    other.show()
    other.activateWindow()
    qtbot.waitUntil(lambda: not window.isActiveWindow(), timeout=SETTLE_TIMEOUT_MS)
    assert not canvas.painting and not doc.in_stroke and doc.can_undo, "the stroke ended, one undo step"
    assert waiting == [False], "what waited for the release came in"


def test_a_mask_image_that_arrives_mid_stroke_waits_for_the_release(qtbot, window, predictor, tmp_path):
    """A mask read on the worker that arrives while the button is held is put in at the release: the stroke
    stays one undo step, and the rest of the drag does not paint over the new mask."""
    from PySide6.QtCore import QEvent, QPointF
    from PySide6.QtGui import QMouseEvent
    from PySide6.QtWidgets import QApplication

    canvas, doc = window.canvases["front"], window.document("front")
    front, _ = body_masks(predictor, seed=3)
    path = tmp_path / "front.png"
    cv2.imwrite(str(path), front.astype(np.uint8) * 255)

    def send(kind, rc, button, buttons):
        p = canvas.to_widget(*rc)
        QApplication.sendEvent(canvas, QMouseEvent(kind, QPointF(p), QPointF(canvas.mapToGlobal(p.toPoint())),
                                                   button, buttons, Qt.KeyboardModifier.NoModifier))

    left = Qt.MouseButton.LeftButton
    send(QEvent.Type.MouseButtonPress, (20, 20), left, left)
    window.load_mask_image("front", str(path))
    qtbot.waitUntil(lambda: "mask_image" not in window._jobs.values(), timeout=SETTLE_TIMEOUT_MS)
    qtbot.wait(50)
    assert doc.in_stroke and doc.mask[20, 20] and not doc.mask[front].any(), "nothing replaced mid-stroke"
    assert not window.settled(), "a mask waits: the window is not settled"
    send(QEvent.Type.MouseMove, (20, 60), left, left)
    send(QEvent.Type.MouseButtonRelease, (20, 60), left, Qt.MouseButton.NoButton)
    assert not doc.in_stroke
    assert (doc.mask == front).mean() > 0.99 and not doc.mask[20, 20:60].any(), "the image came in at the release"
    assert window.subject.history.undo() is doc
    assert doc.mask[20, 20:60].all() and not doc.mask[front].any(), "one undo takes it back to the whole stroke"
    assert window.subject.history.undo() is doc and doc.is_empty, "a second to the empty canvas"
    wait_settled(qtbot, window)


def test_a_file_dialog_opened_mid_stroke_ends_the_stroke(qtbot, window, monkeypatch):
    """A dialog (a shortcut pressed mid-drag) takes the mouse as a message box does: the stroke ends as it opens,
    so the brush does not paint on, and what waits for the stroke's end comes in."""
    from PySide6.QtWidgets import QFileDialog

    canvas, doc = window.canvases["front"], window.document("front")
    press_on(canvas, (60, 60))
    assert doc.in_stroke
    seen = []
    monkeypatch.setattr(QFileDialog, "getOpenFileName", lambda *a, **k: (seen.append(doc.in_stroke), ("", ""))[1])
    assert window.load_mask_image("front") is None  # (the dialog was cancelled)
    assert seen == [False] and not canvas.painting and doc.can_undo


def test_stroke_reconstructs_and_undo_restores(qtbot, window):
    start_from_mean(qtbot, window)
    doc = window.document("front")
    mask0, points0 = doc.snapshot(), mesh_points(window)
    shown0 = window.subject.shown_id
    assert window.subject.shown is not None and window.net_label.text() == "Net: Joint"

    canvas = window.canvases["front"]
    doc.radius_px = 8
    # Widen the waist on the body's left: a vertical stroke just outside the silhouette.
    rows = np.flatnonzero(mask0.any(axis=1))
    r_mid = int((rows[0] + rows[-1]) * 0.45)
    right_edge = np.flatnonzero(mask0[r_mid])[-1]
    qtbot_stroke(qtbot, canvas, [(r_mid - 20 + i * 4, right_edge + 4) for i in range(11)])
    assert not np.array_equal(doc.mask, mask0), "the stroke did not paint"
    qtbot.waitUntil(lambda: window.subject.shown_id > shown0, timeout=SETTLE_TIMEOUT_MS)
    wait_settled(qtbot, window)
    points1 = mesh_points(window)
    assert not np.array_equal(points1, points0), "the mesh did not change"
    # A stroke on the frontal canvas leaves the lateral mask alone: its input and descriptor are reused.
    assert window.subject.shown.prediction.reused == ("lateral",)
    # The body is closed and wound outwards: its back faces are not drawn.
    assert window.body_view.body.actor.prop.culling == "back"
    assert window.last_latency_ms is not None and window.last_latency_ms > 0
    assert "latency" in window.latency_label.text()

    qtbot.keyClick(window, Qt.Key.Key_Z, Qt.KeyboardModifier.ControlModifier)
    assert np.array_equal(doc.mask, mask0)
    shown1 = window.subject.shown_id
    qtbot.waitUntil(lambda: window.subject.shown_id > shown1, timeout=SETTLE_TIMEOUT_MS)
    wait_settled(qtbot, window)
    np.testing.assert_allclose(mesh_points(window), points0, atol=1e-5)

    qtbot.keyClick(window, Qt.Key.Key_Z, Qt.KeyboardModifier.ControlModifier | Qt.KeyboardModifier.ShiftModifier)
    assert not np.array_equal(doc.mask, mask0)


def test_overlays_and_ghost(qtbot, window, predictor):
    front, _ = body_masks(predictor)
    window.document("front").set_mask(front)
    wait_settled(qtbot, window)
    assert window.subject.shown.prediction.net == "frontal"
    ov_front = window.canvases["front"].overlay
    assert ov_front is not None and ov_front.outline and len(ov_front.joints) == len(predictor.space.joint_names)
    assert ov_front.iou is not None and ov_front.iou > 0.5
    # The lateral view is not drawn: it shows the predicted one as a ghost, which the user can start from.
    ghost = window.canvases["lateral"].ghost
    assert ghost is not None and ghost.any()
    window.use_ghost()
    assert np.array_equal(window.document("lateral").mask, ghost)
    wait_settled(qtbot, window)
    assert window.subject.shown.prediction.net == "joint"
    assert window.canvases["lateral"].ghost is None


def test_clear_clears_the_canvas_last_painted_on_and_an_undo_takes_the_ghost_away(qtbot, window, predictor,
                                                                                  tmp_path):
    front, lateral = body_masks(predictor)
    window.document("front").set_mask(front)
    wait_settled(qtbot, window)
    assert window.canvases["lateral"].ghost is not None
    drag(window.canvases["front"], [(60, 60), (90, 120)])
    window.document("lateral").set_mask(lateral)  # loaded, not painted: Clear still means the front canvas
    # the lateral ghost described the body before this mask, and goes with its outline (not when the next
    # body comes)
    assert window.canvases["lateral"].ghost is None and window.canvases["lateral"].overlay is None
    window.clear_view()
    assert window.document("front").is_empty and np.array_equal(window.document("lateral").mask, lateral)


def test_clear_acts_on_the_canvas_under_the_pointer_else_the_current_one(qtbot, window, predictor, tmp_path):
    """Clear cleared the canvas last painted on, also after a mask was loaded into the other one, and nothing
    showed which. Now the current canvas (framed) is the one last painted on or loaded or dropped into, and
    Delete clears the one under the pointer."""
    from PySide6.QtCore import QMimeData, QPoint, QUrl
    from PySide6.QtGui import QCursor, QDropEvent
    from PySide6.QtWidgets import QApplication

    front, lateral = body_masks(predictor)
    path = tmp_path / "lateral.png"
    cv2.imwrite(str(path), lateral.astype(np.uint8) * 255)
    cf, cl = window.canvases["front"], window.canvases["lateral"]
    drag(cf, [(60, 60), (90, 120)])
    assert window.current_view == "front" and cf.current and not cl.current
    window.load_mask_image("lateral", str(path))
    assert window.current_view == "lateral" and cl.current and not cf.current, "the load's canvas is current"
    qtbot.waitUntil(lambda: not window.document("lateral").is_empty, timeout=SETTLE_TIMEOUT_MS)
    window.act["clear"].trigger()
    assert window.document("lateral").is_empty and not window.document("front").is_empty
    window.undo()
    assert (window.document("lateral").mask == lateral).mean() > 0.99, "one undo step"

    QCursor.setPos(cf.mapToGlobal(QPoint(cf.width() // 2, cf.height() // 2)))
    qtbot.waitUntil(lambda: cf.under_pointer)
    qtbot.keyClick(QApplication.focusWidget(), Qt.Key.Key_Delete)
    assert window.document("front").is_empty and not window.document("lateral").is_empty, "the one under the pointer"
    window.undo()
    window.act["clear"].trigger()  # the menu's Clear (opened from the keyboard: the pointer stays on the canvas)
    assert window.document("lateral").is_empty and not window.document("front").is_empty, "the current one"

    mime = QMimeData()
    mime.setUrls([QUrl.fromLocalFile(str(path))])
    cf.dropEvent(QDropEvent(QPoint(50, 50).toPointF(), Qt.DropAction.CopyAction, mime, Qt.MouseButton.NoButton,
                            Qt.KeyboardModifier.NoModifier))
    assert window.current_view == "front", "a drop makes its canvas current"
    wait_settled(qtbot, window)


def test_fill_holes_and_invert_act_on_the_current_canvas_in_one_undo_step(qtbot, window):
    from PySide6.QtWidgets import QMenu

    edit = next(m for m in window.menuBar().findChildren(QMenu) if window.act["clear"] in m.actions())
    assert {window.act["fill_holes"], window.act["invert"]} <= set(edit.actions()), "in the menu with Clear"
    ring = np.zeros(window.doc_shape, bool)
    ring[40:200, 80:180] = True
    ring[90:120, 110:150] = False  # a hole in the body
    ring[150:200, 120:140] = False  # a notch open to the outside: background, not a hole
    front, lateral = window.document("front"), window.document("lateral")
    front.set_mask(ring)
    lateral.set_mask(ring)
    window._set_current_view("lateral")
    depth = lateral.undo_depth
    window.act["fill_holes"].trigger()
    filled = ring.copy()
    filled[90:120, 110:150] = True
    assert np.array_equal(lateral.mask, filled) and np.array_equal(front.mask, ring), "the current canvas only"
    window.act["fill_holes"].trigger()
    assert lateral.undo_depth == depth + 1 and "no holes" in window.statusBar().currentMessage()
    window.act["invert"].trigger()
    assert np.array_equal(lateral.mask, ~filled) and lateral.undo_depth == depth + 2
    window.undo()
    assert np.array_equal(lateral.mask, filled)
    window.undo()
    assert np.array_equal(lateral.mask, ring) and np.array_equal(front.mask, ring)
    wait_settled(qtbot, window)


def test_two_figures_drawn_are_pointed_out_on_the_canvas(qtbot, window, predictor):
    front, _ = body_masks(predictor)
    half = cv2.resize(front.astype(np.uint8), (128, 128), interpolation=cv2.INTER_AREA) > 0  # the body at half size
    two = np.zeros_like(front)
    two[64:192, :128] = half
    two[64:192, 128:] = half  # twice, side by side
    assert ndimage.label(two)[1] == 2
    window.document("front").set_mask(two)
    wait_settled(qtbot, window)
    assert window.canvases["front"].overlay.figures == 2
    assert "2 separate figures" in window.canvases["front"].warning_text
    window.document("front").set_mask(front)
    wait_settled(qtbot, window)
    assert window.canvases["front"].warning_text == ""


def test_a_body_cut_off_by_the_canvas_edge_or_a_gap_is_pointed_out_on_the_canvas(qtbot, window, predictor):
    """Feet run off the canvas's bottom, or cut off by a gap: read as a whole body (or with the feet kept), the
    canvas says so, as the CLI's warnings do."""
    front, _ = body_masks(predictor)
    rows = np.flatnonzero(front.any(axis=1))
    cut = np.zeros_like(front)
    drop = front.shape[0] - 1 - rows[-1] + int(0.15 * (rows[-1] - rows[0]))  # the shins past the bottom edge
    cut[drop:] = front[: front.shape[0] - drop]
    window.document("front").set_mask(cut)
    wait_settled(qtbot, window)
    assert window.canvases["front"].overlay.cut_edges == ("bottom",)
    assert "bottom edge: cut off?" in window.canvases["front"].warning_text
    gap = front.copy()
    gap[rows[-1] - 12 : rows[-1] - 4] = False  # across the ankles (wider than the closing bridges)
    window.document("front").set_mask(gap)
    wait_settled(qtbot, window)
    assert "3 parts apart" in window.canvases["front"].warning_text, window.canvases["front"].warning_text
    window.document("front").set_mask(front)
    wait_settled(qtbot, window)
    assert window.canvases["front"].warning_text == ""


def test_a_mask_file_cut_off_at_its_edge_is_pointed_out_until_the_mask_is_changed(qtbot, window, predictor,
                                                                                   tmp_path):
    """A file whose body runs into its bottom edge is framed, with a margin, into the canvas: the canvas's own
    repairs no longer see the edge, so the file's note stays on the canvas until the mask is changed."""
    front, _ = body_masks(predictor)
    rows = np.flatnonzero(front.any(axis=1))
    path = tmp_path / "no_feet.png"
    cv2.imwrite(str(path), front[: rows[0] + int(0.85 * (rows[-1] - rows[0]))].astype(np.uint8) * 255)
    window.load_mask_image("front", str(path))
    canvas = window.canvases["front"]
    qtbot.waitUntil(lambda: not window.document("front").is_empty, timeout=SETTLE_TIMEOUT_MS)
    wait_settled(qtbot, window)
    assert "the file's body runs into its bottom edge" in canvas.warning_text, canvas.warning_text
    assert "touches_edge" not in [s["step"] for s in window.subject.shown.prediction.repairs["front"]]
    drag(canvas, [(20, 20), (24, 24)])
    wait_settled(qtbot, window)
    assert "the file's body" not in canvas.warning_text


def test_brush_keys_wheel_and_mirror(qtbot, window):
    doc = window.document("front")
    r0 = doc.radius_px
    qtbot.keyClick(window, Qt.Key.Key_BracketRight)
    assert doc.radius_px > r0 and window.document("lateral").radius_px == doc.radius_px
    qtbot.keyClick(window, Qt.Key.Key_BracketLeft)
    qtbot.keyClick(window, Qt.Key.Key_BracketLeft)
    assert doc.radius_px < r0
    assert window.radius_spin.value() == pytest.approx(doc.radius_px)
    from PySide6.QtCore import QPoint, QPointF
    from PySide6.QtGui import QWheelEvent

    canvas, r1 = window.canvases["front"], doc.radius_px
    at = QPointF(canvas.width() / 2, canvas.height() / 2)
    wheel = QWheelEvent(at, canvas.mapToGlobal(at), QPoint(0, 0), QPoint(0, 120), Qt.MouseButton.NoButton,
                        Qt.KeyboardModifier.NoModifier, Qt.ScrollPhase.NoScrollPhase, False)
    canvas.event(wheel)  # a notch of the wheel over a canvas: the brush grows
    assert doc.radius_px > r1 and window.radius_spin.value() == pytest.approx(doc.radius_px, abs=0.05)
    window.set_mirror(True)
    drag(window.canvases["front"], [(100, 60), (120, 60)])
    m = doc.mask
    assert m.any() and np.array_equal(m, m[:, ::-1])
    window.set_tool("eraser")
    drag(window.canvases["front"], [(100, 60), (120, 60)])
    assert not doc.mask.any()
    # a radius typed into the box: once confirmed, the keys are the canvas's again (the box kept them)
    window.radius_spin.setFocus()
    window.radius_spin.lineEdit().selectAll()
    qtbot.keyClicks(window.radius_spin, "9")
    qtbot.keyClick(window.radius_spin, Qt.Key.Key_Return)
    assert doc.radius_px == pytest.approx(9.0)
    qtbot.keyClick(window.focusWidget(), Qt.Key.Key_B)
    assert doc.tool == "brush"


def test_each_canvas_zooms_on_its_own_keys_and_paints_through_the_zoom(qtbot, window):
    """+ and 0 reach the canvas with the keys past the window's one-key shortcuts; the other canvas keeps its
    fitted view; a stroke on the zoomed canvas paints where the pointer is and is predicted from."""
    from PySide6.QtWidgets import QApplication

    front, lateral = window.canvases["front"], window.canvases["lateral"]
    front.setFocus()
    for _ in range(3):
        qtbot.keyClick(QApplication.focusWidget(), Qt.Key.Key_Plus)
    assert front.zoomed and not lateral.zoomed and "%" in front.header_text
    assert front.scale == pytest.approx(front.fit_scale() * 1.25 ** 3)
    drag(front, [(120, 118), (120, 138)])
    doc = window.document("front")
    assert doc.mask[120, 118:139].all() and doc.undo_depth == 1
    wait_settled(qtbot, window)
    qtbot.keyClick(QApplication.focusWidget(), Qt.Key.Key_0)
    assert not front.zoomed and "%" not in front.header_text


def test_the_keys_stay_with_the_canvas_after_a_toolbar_control(qtbot, window):
    """A click on the radius box's arrow, or an item picked in the Net box, gave the box the keys: B, E, [, ] and
    Ctrl+Z did nothing until a canvas was clicked, which paints a dab. Now the box hands them back, and a canvas
    takes them when the pointer enters it (not from a text being typed)."""
    from PySide6.QtCore import QPoint, QPointF
    from PySide6.QtGui import QEnterEvent, QWheelEvent
    from PySide6.QtWidgets import QApplication

    canvas, doc = window.canvases["front"], window.document("front")
    drag(canvas, [(100, 100), (120, 120)])
    canvas.setFocus()
    spin, r0 = window.radius_spin, doc.radius_px
    qtbot.mouseClick(spin, Qt.MouseButton.LeftButton, pos=QPoint(spin.width() - 5, 4))  # the up arrow
    assert doc.radius_px > r0
    r1 = doc.radius_px
    qtbot.wait(600)  # (the arrow's auto-repeat would have stepped again by now)
    assert doc.radius_px == r1
    qtbot.keyClick(QApplication.focusWidget(), Qt.Key.Key_E)
    assert doc.tool == "eraser"
    qtbot.keyClick(QApplication.focusWidget(), Qt.Key.Key_BracketRight)
    assert doc.radius_px > r1
    qtbot.keyClick(QApplication.focusWidget(), Qt.Key.Key_Z, Qt.KeyboardModifier.ControlModifier)
    assert doc.is_empty, "Ctrl+Z undid the stroke"
    spin.setFocus()
    r2 = doc.radius_px
    at = QPointF(spin.width() / 2, spin.height() / 2)
    QApplication.sendEvent(spin, QWheelEvent(at, spin.mapToGlobal(at), QPoint(0, 0), QPoint(0, 120),
                                             Qt.MouseButton.NoButton, Qt.KeyboardModifier.NoModifier,
                                             Qt.ScrollPhase.NoScrollPhase, False))
    assert doc.radius_px > r2 and QApplication.focusWidget() is canvas, "a notch of the wheel hands them back too"

    combo = window.net_combo
    qtbot.mouseClick(combo, Qt.MouseButton.LeftButton)
    qtbot.waitUntil(combo.view().isVisible)
    qtbot.keyClick(combo.view(), Qt.Key.Key_Down)
    qtbot.keyClick(combo.view(), Qt.Key.Key_Return)
    qtbot.waitUntil(lambda: not combo.view().isVisible())
    assert window.net == "frontal"
    qtbot.keyClick(QApplication.focusWidget(), Qt.Key.Key_B)
    assert doc.tool == "brush"

    def enter(c):
        at = QPointF(c.width() / 2, c.height() / 2)
        QApplication.sendEvent(c, QEnterEvent(at, at, QPointF(c.mapToGlobal(at))))

    window.subjects_panel.swap_lateral.setFocus()
    enter(window.canvases["lateral"])
    assert QApplication.focusWidget() is window.canvases["lateral"]
    spin.setFocus()  # a radius being typed in keeps the keys
    enter(canvas)
    assert QApplication.focusWidget() is spin
    combo.setFocus(Qt.FocusReason.TabFocusReason)  # and so does a combo box tabbed to, to be typed in
    enter(canvas)
    assert QApplication.focusWidget() is combo
    stature = window.export_panel.height_cm
    qtbot.mouseClick(stature.lineEdit(), Qt.MouseButton.LeftButton, pos=QPoint(5, 5))
    assert QApplication.focusWidget() is stature, "a click into another box's text is not taken back by the radius'"


def test_heatmap_vs_reference(qtbot, window, predictor):
    start_from_mean(qtbot, window)
    assert window.effective_heatmap() == "silhouette"
    window.pin_reference()
    assert window.effective_heatmap() == "reference"
    values = window.heatmap_values()
    assert values is not None and np.allclose(values, 0.0, atol=1e-3)
    front, lateral = body_masks(predictor, seed=5)
    window.document("front").set_mask(front)
    window.document("lateral").set_mask(lateral)
    wait_settled(qtbot, window)
    values = window.heatmap_values()
    assert values.shape == (N_VERTICES,) and values.max() > 1.0  # mm
    assert window.body_view.body.actor.mapper.scalar_visibility
    window.act["overlap"].setChecked(True)
    assert window.body_view.reference.actor.visibility


def test_a_heatmap_with_nothing_to_measure_against_says_why_it_is_off(qtbot, window):
    """The "reference" heatmap with no reference pinned, or "scan" with no scan, turned the colours off and said
    nothing: the status bar says what is missing, once (not at every body), and the map shows once it is there."""
    start_from_mean(qtbot, window)
    bar = window.statusBar()
    window.set_heatmap_mode("reference")
    assert not window.body_view.body.actor.mapper.scalar_visibility
    assert "no reference is pinned" in bar.currentMessage()
    bar.clearMessage()
    window._update_heatmap(window.subject)  # (the next body)
    assert bar.currentMessage() == ""
    window.set_heatmap_mode("scan")
    assert "no scan is loaded" in bar.currentMessage()
    window.set_heatmap_mode("reference")
    window.pin_reference()
    assert window.body_view.body.actor.mapper.scalar_visibility


# ---------------------------------------------------------------- subjects
def test_swap_gives_two_different_bodies(qtbot, window, predictor):
    for name, seed in (("A", None), ("B", 11)):
        front, lateral = body_masks(predictor, seed=seed)
        window.document("front", name).set_mask(front)
        window.document("lateral", name).set_mask(lateral)
    wait_settled(qtbot, window)
    window.swap("lateral")
    qtbot.waitUntil(lambda: getattr(window, "swap_result", None) is not None, timeout=SETTLE_TIMEOUT_MS)
    r = window.swap_result
    ab, ba = r["A front + B lateral"].vertices, r["B front + A lateral"].vertices
    assert not np.allclose(ab, ba, atol=1e-4)
    assert window.body_view.comparing
    window.end_comparison()
    assert not window.body_view.comparing


def test_keep_swap_exchanges_the_masks_and_undo_restores_them(qtbot, window, predictor):
    masks = {}
    for name, seed in (("A", None), ("B", 11)):
        masks[name] = body_masks(predictor, seed=seed)
        window.document("front", name).set_mask(masks[name][0])
        window.document("lateral", name).set_mask(masks[name][1])
    wait_settled(qtbot, window)
    lat_a, lat_b = window.document("lateral", "A").snapshot(), window.document("lateral", "B").snapshot()
    front_a = window.document("front", "A").snapshot()
    window.swap("lateral")
    qtbot.waitUntil(lambda: window.subjects_panel.keep.isEnabled(), timeout=SETTLE_TIMEOUT_MS)
    window.subjects_panel.keep.click()
    assert not window.body_view.comparing and not window.subjects_panel.keep.isEnabled()
    np.testing.assert_array_equal(window.document("lateral", "A").snapshot(), lat_b)
    np.testing.assert_array_equal(window.document("lateral", "B").snapshot(), lat_a)
    np.testing.assert_array_equal(window.document("front", "A").snapshot(), front_a)
    wait_settled(qtbot, window)  # A's body is now the one from A's front and B's lateral
    expected = window.swap_result["A front + B lateral"].vertices
    np.testing.assert_allclose(window.subjects["A"].shown.prediction.vertices, expected, atol=1e-4)
    window.document("lateral", "A").undo()
    np.testing.assert_array_equal(window.document("lateral", "A").snapshot(), lat_a)


def test_subjects_have_their_own_masks(qtbot, window, predictor):
    front, lateral = body_masks(predictor)
    window.document("front").set_mask(front)
    window.subjects_panel.select("B")
    assert window.active == "B" and window.canvases["front"].document is window.document("front", "B")
    assert window.document("front").is_empty


# -------------------------------------------------------------------- scan
def test_import_scan_gives_masks_and_body(qtbot, window, predictor, tmp_path):
    pytest.importorskip("shapemask_studio.core.scan_import")
    from shapemask_studio.core.export import to_canonical, to_obj

    space = predictor.space
    v = space.to_vertices(space.sample(1, np.random.default_rng(2))[0])
    path = tmp_path / "scan.obj"
    path.write_text(to_obj(to_canonical(v, 175.0), space.faces))
    assert not window.act["show_scan"].isEnabled()  # (no scan to show)
    window.import_scan(str(path))
    qtbot.waitUntil(lambda: bool(window.scan is not None or window.errors), timeout=SETTLE_TIMEOUT_MS)
    assert window.scan is not None, window.errors
    assert not window.document("front").is_empty and not window.document("lateral").is_empty
    wait_settled(qtbot, window)
    subj = window.subject
    assert subj.shown.frame == "scan" and subj.extras.scan_error_mm is not None
    assert window.effective_heatmap() == "scan"
    assert np.isfinite(subj.extras.scan_error_mm).all()
    assert not any("lies far from the scan" in e for e in window.errors), "a whole scan fits: no warning"
    assert window.scan_panel.repairs.count() >= 1
    # The skeleton shows over the scan too, placed as the body is (it was hidden, the body see-through for none).
    window.body_view.set_skeleton_visible(True)
    points, actor = window.body_view._skel_points
    body = subj.shown.display_vertices
    assert actor.visibility and window.body_view.body.actor.prop.opacity < 1
    assert np.all(points.points >= body.min(axis=0) - 1e-3) and np.all(points.points <= body.max(axis=0) + 1e-3)
    assert np.ptp(points.points[:, 2]) > 0.6 * np.ptp(body[:, 2])  # (in metres, as the scan)
    # View > Show scan hides the scan, and shows it again
    scan_actor = window.body_view._scan_actor
    assert window.act["show_scan"].isEnabled() and scan_actor.visibility
    window.act["show_scan"].setChecked(False)
    assert not scan_actor.visibility
    window.act["show_scan"].setChecked(True)
    assert scan_actor.visibility
    # Overlap did nothing over a scan (the reference is not fitted onto it): it is off, and says why
    overlap = window.act["overlap"]
    assert not overlap.isEnabled() and "scan" in overlap.toolTip()
    # the scan's masks replaced both views as one step: one undo takes both back
    window.undo()
    assert window.document("front").is_empty and window.document("lateral").is_empty
    window.remove_scan()
    assert not window.act["show_scan"].isEnabled()
    assert overlap.isEnabled() and "scan" not in overlap.toolTip()


def test_a_body_shown_over_a_scan_is_exported_over_it_in_its_frame_and_units(qtbot, window, predictor, tmp_path):
    """The app wrote such a body in the canonical frame (metres, Z up, feet at 0): 1000 times too small beside a
    scan in mm, lying on another axis, elsewhere. As the CLI does, it is written where the 3D view shows it."""
    pytest.importorskip("shapemask_studio.core.scan_import")
    from scipy.spatial import cKDTree

    from shapemask_studio.core.export import to_canonical, to_obj

    space = predictor.space
    v = space.to_vertices(space.sample(1, np.random.default_rng(2))[0])
    c = to_canonical(v, 175.0) * 1000.0
    scan_points = np.c_[c[:, 0], c[:, 2], -c[:, 1]] + [500.0, 20.0, -300.0]  # millimetres, Y up, off the origin
    path = tmp_path / "scan_mm_yup.obj"
    path.write_text(to_obj(scan_points, space.faces))
    window.import_scan(str(path))
    qtbot.waitUntil(lambda: bool(window.scan is not None or window.errors), timeout=SETTLE_TIMEOUT_MS)
    assert window.scan is not None, window.errors
    wait_settled(qtbot, window)
    assert window.subject.shown.frame == "scan"
    window.export("obj", str(tmp_path / "fitted.obj"))
    window.export("skeleton", str(tmp_path / "fitted.json"))
    qtbot.waitUntil(lambda: (tmp_path / "fitted.json").exists() and (tmp_path / "fitted.obj").exists(),
                    timeout=SETTLE_TIMEOUT_MS)
    text = (tmp_path / "fitted.obj").read_text()
    assert "in the scan's frame and units (mm, up +y" in text[:400]
    fitted = np.array([line.split()[1:4] for line in text.splitlines() if line.startswith("v ")], float)
    assert np.median(cKDTree(scan_points).query(fitted)[0]) < 30.0  # mm: over the scan
    skel = json.loads((tmp_path / "fitted.json").read_text())
    assert skel["units"] == "mm" and skel["height_cm"] == pytest.approx(175.0, abs=1.0)
    joints = np.array([j["position"] for j in skel["joints"]])
    assert np.all(joints.min(axis=0) >= fitted.min(axis=0)) and np.all(joints.max(axis=0) <= fitted.max(axis=0))


def test_the_export_panels_y_up_box_writes_the_body_and_skeleton_y_up(qtbot, window, predictor, tmp_path):
    draw_body(qtbot, window, predictor)
    window.export("obj", str(tmp_path / "z.obj"))
    window.export_panel.y_up.setChecked(True)
    window.export("obj", str(tmp_path / "y.obj"))
    window.export("skeleton", str(tmp_path / "y.json"))
    qtbot.waitUntil(lambda: all((tmp_path / n).exists() for n in ("z.obj", "y.obj", "y.json")),
                    timeout=SETTLE_TIMEOUT_MS)
    z, y = ([line.split()[1:4] for line in (tmp_path / n).read_text().splitlines() if line.startswith("v ")]
            for n in ("z.obj", "y.obj"))
    z, y = np.asarray(z, float), np.asarray(y, float)
    np.testing.assert_allclose(y, np.c_[z[:, 0], z[:, 2], -z[:, 1]], atol=1e-6)
    assert json.loads((tmp_path / "y.json").read_text())["frame"].startswith("Y up")


def test_the_measurements_shown_are_exported_as_csv(qtbot, window, predictor, tmp_path):
    import csv

    draw_body(qtbot, window, predictor)
    window.export("measurements", str(tmp_path / "m.csv"))
    qtbot.waitUntil(lambda: (tmp_path / "m.csv").exists(), timeout=SETTLE_TIMEOUT_MS)
    rows = list(csv.reader((tmp_path / "m.csv").open(encoding="utf-8-sig", newline="")))  # (it has a byte-order mark)
    assert rows[0] == ["measurement", "cm", "definition"]
    table = {r[0]: r[1] for r in rows[1:] if r[0] != "source"}
    shown = window.measurements.values
    assert set(table) == set(shown) and all(float(table[k]) == pytest.approx(shown[k], abs=0.05) for k in shown)
    assert rows[-1][0] == "source" and "subject A" in rows[-1][2] and "stature 170 cm" in rows[-1][2]


def test_the_scan_panel_sets_the_unit_up_and_facing_and_imports_again(qtbot, window, predictor, tmp_path):
    """Where detection gets a scan's frame wrong, the Scan panel's boxes give it: a unit that makes a giant is
    refused with what to set, and setting the boxes imports the same scan again with them (the panel says what
    was detected and what was given)."""
    from shapemask_studio.core.export import to_canonical, to_obj

    space = predictor.space
    v = space.to_vertices(space.sample(1, np.random.default_rng(2))[0])
    path = tmp_path / "scan_mm.obj"
    path.write_text(to_obj(to_canonical(v, 175.0) * 1000.0, space.faces))  # millimetres, Z up, facing -Y
    boxes = window.scan_panel.frame_boxes
    boxes["unit"].setCurrentText("cm")  # (no scan yet: nothing is imported)
    assert window.scan_path is None and "scan" not in window._jobs.values()
    n = len(window.errors)
    window.import_scan(str(path))
    qtbot.waitUntil(lambda: len(window.errors) > n, timeout=SETTLE_TIMEOUT_MS)
    assert window.scan is None and "in the unit given (cm) the scan is 17.5 m tall" in window.errors[-1]
    assert "mm would make it 1.75 m" in window.errors[-1], window.errors[-1]
    boxes["unit"].setCurrentText("auto")  # imported again, the unit detected
    qtbot.waitUntil(lambda: window.scan is not None or len(window.errors) > n + 1, timeout=SETTLE_TIMEOUT_MS)
    assert window.scan is not None and window.scan.detected["unit"] == "mm", window.errors[n + 1:]
    assert "unit mm (detected)" in window.scan_panel.info.text()
    first = window.scan
    boxes["facing"].setCurrentText("-y")
    qtbot.waitUntil(lambda: window.scan is not first, timeout=SETTLE_TIMEOUT_MS)
    assert window.scan.detected["facing_source"] == "given" and "facing -y (given)" in window.scan_panel.info.text()
    assert window.scan_panel.frame() == {"unit": None, "up": None, "facing": "-y"}
    wait_settled(qtbot, window)
    window.remove_scan()
    boxes["facing"].setCurrentText("auto")  # no scan: nothing imported again
    assert window.scan is None and "scan" not in window._jobs.values()
    doll = tmp_path / "doll.obj"  # 35 cm tall in metres: no unit makes it a person, the nearest is kept
    doll.write_text(to_obj(to_canonical(v, 175.0) * 0.2, space.faces))
    n = len(window.errors)
    window.import_scan(str(doll))
    qtbot.waitUntil(lambda: len(window.errors) > n, timeout=SETTLE_TIMEOUT_MS)
    assert window.scan is None and "not a person's height: set its Unit" in window.errors[-1], window.errors[-1]


def test_closing_during_a_scan_import_stops_it_at_its_next_stage(qtbot, make_window, predictor, tmp_path,
                                                                  monkeypatch):
    """The window closes while a large scan is still being read: the import stops when the reading ends, the
    later stages (cleaning, the facings) never run, and the window is gone at once rather than frozen."""
    import threading
    import time

    from shapemask_studio.core import scan_import
    from shapemask_studio.core.export import to_canonical, to_obj

    space = predictor.space
    path = tmp_path / "scan.obj"
    path.write_text(to_obj(to_canonical(space.mean, 175.0), space.faces))
    reading, cleaned = threading.Event(), []
    read_mesh, clean_mesh = scan_import.read_mesh, scan_import.clean_mesh

    def slow_read(p):
        reading.set()
        time.sleep(1.0)  # a large file
        return read_mesh(p)

    monkeypatch.setattr(scan_import, "read_mesh", slow_read)
    monkeypatch.setattr(scan_import, "clean_mesh", lambda *a, **k: cleaned.append(1) or clean_mesh(*a, **k))
    window = make_window()
    qtbot.waitUntil(lambda: window.model_ready, timeout=SETTLE_TIMEOUT_MS)
    window.import_scan(str(path))
    assert reading.wait(10)
    window.close()
    assert not window.isVisible()
    for lane in window.worker._lanes.values():
        lane.thread.join(10)  # (close waits up to 5 s a lane; a loaded machine may take longer)
    assert not cleaned, "the import went on after the window closed"


def test_a_scan_import_goes_to_the_subject_that_asked(qtbot, window, predictor, tmp_path):
    from shapemask_studio.core.export import to_canonical, to_obj

    space = predictor.space
    path = tmp_path / "scan.obj"
    path.write_text(to_obj(to_canonical(space.mean, 175.0), space.faces))
    assert window.active == "A"
    window.import_scan(str(path))
    window.subjects_panel.subject_selected.emit("B")  # the user moves on to B while A's scan loads
    qtbot.waitUntil(lambda: bool(window.scan is not None or window.errors), timeout=SETTLE_TIMEOUT_MS)
    assert window.scan is not None, window.errors
    assert not window.document("front", "A").is_empty and window.document("front", "B").is_empty
    assert window.active == "B"


def test_a_scan_removed_while_it_imports_stays_removed_and_the_boxes_import_into_its_subject(
        qtbot, window, predictor, tmp_path, monkeypatch):
    """Remove scan while the import runs: the scan does not come back when the import ends (before, it came
    back, over the subject's masks, with the boxes no longer tied to it). The Scan panel's boxes import the scan
    again into the subject it was imported into, not the one shown; and a newer import stops the older one."""
    import threading
    import time

    from shapemask_studio.core import scan_import
    from shapemask_studio.core.export import to_canonical, to_obj

    space = predictor.space
    path = tmp_path / "scan.obj"
    path.write_text(to_obj(to_canonical(space.mean, 175.0), space.faces))
    reading, read_mesh = threading.Event(), scan_import.read_mesh

    def slow_read(p):
        reading.set()
        time.sleep(0.5)
        return read_mesh(p)

    monkeypatch.setattr(scan_import, "read_mesh", slow_read)
    n = len(window.errors)
    window.import_scan(str(path))
    assert reading.wait(10)
    window.remove_scan()
    qtbot.waitUntil(lambda: not window.worker.busy("jobs"), timeout=SETTLE_TIMEOUT_MS)
    qtbot.wait(100)
    assert window.scan is None and window.document("front", "A").is_empty
    assert len(window.errors) == n, window.errors[n:]  # (the import stopped: no error to show)

    first = window.import_scan(str(path))
    second = window.import_scan(str(path))  # (the first, stopped, never lands)
    qtbot.waitUntil(lambda: window.scan is not None or len(window.errors) > n, timeout=SETTLE_TIMEOUT_MS)
    assert window.scan is not None and first not in window._jobs and second not in window._jobs, window.errors
    assert len(window.errors) == n and window.scan_subject == "A"
    window.subjects_panel.subject_selected.emit("B")
    shown = window.scan
    window.scan_panel.frame_boxes["unit"].setCurrentText("m")
    qtbot.waitUntil(lambda: window.scan is not shown or len(window.errors) > n, timeout=SETTLE_TIMEOUT_MS)
    assert window.scan is not shown and window.scan.detected["unit_source"] == "given", window.errors[n:]
    assert window.document("front", "B").is_empty and not window.document("front", "A").is_empty


def test_a_save_does_not_wait_behind_a_scan_import(qtbot, window, predictor, tmp_path, monkeypatch):
    """Files are written on a lane of their own: a session saved while a large scan imports is on disk before
    the import ends (it waited behind it, for tens of seconds with a large scan)."""
    import threading

    from shapemask_studio.core import scan_import
    from shapemask_studio.core.export import to_canonical, to_obj

    space = predictor.space
    path = tmp_path / "scan.obj"
    path.write_text(to_obj(to_canonical(space.mean, 175.0), space.faces))
    reading, release, read_mesh = threading.Event(), threading.Event(), scan_import.read_mesh

    def slow_read(p):
        reading.set()
        release.wait(20)
        return read_mesh(p)

    monkeypatch.setattr(scan_import, "read_mesh", slow_read)
    draw_body(qtbot, window, predictor)
    window.import_scan(str(path))
    assert reading.wait(10)
    saved = tmp_path / "s.smsession"
    window.save_session(str(saved))
    try:
        qtbot.waitUntil(saved.exists, timeout=10_000)
    finally:
        release.set()
    assert window.scan is None  # (the import still ran)
    qtbot.waitUntil(lambda: window.scan is not None or bool(window.errors), timeout=SETTLE_TIMEOUT_MS)


def test_a_scan_import_fits_its_own_subject_only_even_with_the_same_masks(qtbot, window, predictor, tmp_path):
    """The subject the scan was imported into is drawn in the scan's frame, the other not (its masks are not the
    scan's: fitted onto it, its body was exported in that scan's frame and units), and the same scan imported
    again (the masks unchanged) is fitted again."""
    from shapemask_studio.core.export import to_canonical, to_obj

    space = predictor.space
    window.subjects_panel.select("B")
    front, lateral = body_masks(predictor, seed=3)
    window.document("front").set_mask(front)
    window.document("lateral").set_mask(lateral)
    wait_settled(qtbot, window)
    window.subjects_panel.select("A")
    path = tmp_path / "scan.obj"
    path.write_text(to_obj(to_canonical(space.mean, 180.0), space.faces))
    for _ in range(2):
        window.import_scan(str(path))
        qtbot.waitUntil(lambda: bool(window.scan is not None or window.errors), timeout=SETTLE_TIMEOUT_MS)
        assert window.scan is not None, window.errors
        wait_settled(qtbot, window)
        assert window.subjects["A"].shown.frame == "scan" and window.subjects["B"].shown.frame == "normalized"
        window.remove_scan()
        wait_settled(qtbot, window)
        assert window.subjects["B"].shown.frame != "scan"


# ------------------------------------------------------------------ export
def test_export_obj_skeleton_masks(qtbot, window, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    start_from_mean(qtbot, window)
    window.export_panel.height_cm.setValue(180.0)
    wait_settled(qtbot, window)
    obj, js, masks = tmp_path / "body.obj", tmp_path / "skel.json", tmp_path / "masks"
    masks.mkdir()
    window.export("obj", str(obj))
    window.export("skeleton", str(js))
    window.export("masks", str(masks))
    qtbot.waitUntil(lambda: obj.exists() and js.exists() and (masks / "lateral.png").exists(),
                    timeout=SETTLE_TIMEOUT_MS)
    mesh = trimesh.load(str(obj), process=False)
    assert len(mesh.vertices) == N_VERTICES
    assert mesh.vertices[:, 2].max() - mesh.vertices[:, 2].min() == pytest.approx(1.80, abs=1e-3)
    data = json.loads(js.read_text())
    assert len(data["joints"]) == len(window.space.joint_names)
    from shapemask_studio.core.masks import read_mask_image

    assert np.array_equal(read_mask_image(masks / "front.png"), window.document("front").mask)


def test_a_new_stature_measures_the_body_shown_again_and_keeps_it(qtbot, window):
    """The stature scales the measurements, not the body: the body shown (refined or not) stays, and the
    measurements follow the new stature."""
    start_from_mean(qtbot, window)
    subj = window.subject
    shown, shown_id = subj.shown, subj.shown_id
    waist = window.measurements.values["waist"]
    assert "170 cm" in window.measurements.note.text()
    window.export_panel.height_cm.setValue(187.0)
    wait_settled(qtbot, window)
    assert subj.shown is shown and subj.shown_id == shown_id, "not predicted again"
    assert "187 cm" in window.measurements.note.text() and window.measurements.values["stature"] == 187.0
    assert window.measurements.values["waist"] == pytest.approx(waist * 187.0 / 170.0, rel=1e-3)


def test_each_subject_has_its_own_stature(qtbot, window, monkeypatch, tmp_path):
    """Two people of different heights: the Export panel's stature is the shown subject's; a change measures that
    subject's body again and not the other's, which keeps its own; its exports are at its own stature."""
    start_from_mean(qtbot, window)
    window.subjects_panel.subject_selected.emit("B")
    start_from_mean(qtbot, window)
    asked = []
    measure = window.worker.measure
    monkeypatch.setattr(window.worker, "measure", lambda key, *a: (asked.append(key), measure(key, *a))[1])
    window.export_panel.height_cm.setValue(182.0)
    wait_settled(qtbot, window)
    assert asked == ["B"], "the other subject is not measured again"
    assert window.height_cm == 182.0 and window.measurements.values["stature"] == 182.0
    assert "182 cm" in window.measurements.note.text()
    window.subjects_panel.subject_selected.emit("A")
    wait_settled(qtbot, window)
    assert window.export_panel.height_cm.value() == 170.0 and window.height_cm == 170.0
    assert window.measurements.values["stature"] == 170.0 and "170 cm" in window.measurements.note.text()
    assert asked == ["B"], "showing a subject measures nothing again"
    window.export("measurements", str(tmp_path / "a.csv"))
    window.subjects_panel.subject_selected.emit("B")
    wait_settled(qtbot, window)
    assert window.export_panel.height_cm.value() == 182.0 and window.measurements.values["stature"] == 182.0
    window.export("measurements", str(tmp_path / "b.csv"))
    window.export("obj", str(tmp_path / "b.obj"))
    qtbot.waitUntil(lambda: all((tmp_path / n).exists() for n in ("a.csv", "b.csv", "b.obj")),
                    timeout=SETTLE_TIMEOUT_MS)
    assert "stature 170 cm" in (tmp_path / "a.csv").read_text(encoding="utf-8-sig")
    assert "stature 182 cm" in (tmp_path / "b.csv").read_text(encoding="utf-8-sig")
    z = np.array([line.split()[3] for line in (tmp_path / "b.obj").read_text().splitlines()
                  if line.startswith("v ")], float)
    assert np.ptp(z) == pytest.approx(1.82, abs=1e-3)


def test_a_scan_sets_the_stature_of_its_own_subject_only(qtbot, window, predictor, tmp_path):
    """A scan imported into B gives B the scanned person's height; A, shown meanwhile, keeps its own (it was
    measured and exported at the scanned person's)."""
    pytest.importorskip("shapemask_studio.core.scan_import")
    from shapemask_studio.core.export import to_canonical, to_obj

    space = predictor.space
    path = tmp_path / "scan.obj"
    path.write_text(to_obj(to_canonical(space.mean, 175.0), space.faces))
    start_from_mean(qtbot, window)
    window.export_panel.height_cm.setValue(160.0)
    wait_settled(qtbot, window)
    window.import_scan(str(path), subject="B")
    qtbot.waitUntil(lambda: bool(window.scan is not None or window.errors), timeout=SETTLE_TIMEOUT_MS)
    assert window.scan is not None, window.errors
    wait_settled(qtbot, window)
    assert window.active == "A" and window.height_cm == 160.0 and window.export_panel.height_cm.value() == 160.0
    assert window.measurements.values["stature"] == 160.0
    window.subjects_panel.subject_selected.emit("B")
    wait_settled(qtbot, window)
    assert window.height_cm == pytest.approx(175.0, abs=1.0)
    assert window.export_panel.height_cm.value() == window.height_cm
    assert window.subject.extras.height_cm == window.height_cm
    assert window.subjects["A"].height_cm == 160.0


def test_a_session_keeps_each_subjects_stature(qtbot, make_window, window, predictor, tmp_path):
    """Saved with both statures (and the shown one's as "height_cm", which older versions read); a change of
    the other subject's alone is unsaved; opened, each subject has its own again."""
    from shapemask_studio.core.session import load_session

    front, lateral = body_masks(predictor, seed=4)
    for name in ("A", "B"):
        window.document("front", name).set_mask(front)
    window.export_panel.height_cm.setValue(160.0)
    window.subjects_panel.subject_selected.emit("B")
    window.export_panel.height_cm.setValue(185.0)
    path = tmp_path / "two.smsession"
    job = window.save_session(str(path))
    qtbot.waitUntil(lambda: job not in window._jobs, timeout=SETTLE_TIMEOUT_MS)
    settings = load_session(path.read_bytes()).settings
    assert settings["statures"] == {"A": 160.0, "B": 185.0} and settings["height_cm"] == 185.0
    assert not window._unsaved()
    window.subjects_panel.subject_selected.emit("A")
    assert not window._unsaved(), "showing another subject changes no stature"
    window.export_panel.height_cm.setValue(161.0)
    assert window._unsaved() and window._autosave_dirty
    window.export_panel.height_cm.setValue(160.0)
    assert not window._unsaved()

    other = make_window()
    other.open_session(str(path))
    qtbot.waitUntil(lambda: not other.document("front").is_empty, timeout=SETTLE_TIMEOUT_MS)
    assert other.active == "B" and other.height_cm == 185.0 and other.export_panel.height_cm.value() == 185.0
    other.subjects_panel.subject_selected.emit("A")
    assert other.height_cm == 160.0 and other.export_panel.height_cm.value() == 160.0


def test_an_older_sessions_one_stature_is_every_subjects_and_odd_statures_are_left_out(qtbot, window, predictor,
                                                                                       tmp_path):
    from shapemask_studio.core.session import SessionState, SubjectState, save_session

    front, lateral = body_masks(predictor, seed=5)
    subjects = {n: SubjectState(front, lateral, f"Subject {n}") for n in ("A", "B")}

    def open_with(settings):
        path = tmp_path / "s.smsession"
        path.write_bytes(save_session(SessionState(subjects=subjects, active="A", settings=settings)))
        window.open_session(str(path))
        qtbot.waitUntil(lambda: "session_read" not in window._jobs.values(), timeout=SETTLE_TIMEOUT_MS)
        return {n: window.subjects[n].height_cm for n in ("A", "B")}

    assert open_with({"height_cm": 181.0}) == {"A": 181.0, "B": 181.0}
    assert window.export_panel.height_cm.value() == 181.0
    # (where it has statures, "height_cm" is the shown one's only: a stature out of range, not a number or of a
    # subject this app has not is left out, and that subject keeps its own)
    assert open_with({"height_cm": 190.0, "statures": {"A": 175, "B": 400.0, "C": 160.0}}) == {"A": 175.0,
                                                                                             "B": 181.0}
    assert open_with({"statures": {"A": "tall", "B": True}}) == {"A": 175.0, "B": 181.0}
    window.subjects_panel.subject_selected.emit("B")
    assert window.height_cm == 181.0 and window.export_panel.height_cm.value() == 181.0


def test_the_skeleton_and_overlap_toggles_render_the_view_again(qtbot, window):
    """A toggle that changes what the 3D view shows schedules a render: the view does not stay as it was
    last drawn until something else renders it."""
    start_from_mean(qtbot, window)
    view = window.body_view
    renders = []
    plotter_render = view.plotter.render
    view.plotter.render = lambda: (renders.append(1), plotter_render())
    for toggle in (lambda: view.set_skeleton_visible(True), lambda: view.set_overlap(True),
                   lambda: view.set_reference(window.space.mean)):
        before = len(renders)
        toggle()
        qtbot.waitUntil(lambda: len(renders) > before and not view.render_pending, timeout=5000)


def test_the_mean_body_and_clear_both_are_one_undo_step_each(qtbot, window):
    front, lateral = window.document("front"), window.document("lateral")
    front.paint_stroke([(30, 30)])
    start_from_mean(qtbot, window)
    window.clear_all()
    assert front.is_empty and lateral.is_empty
    window.undo()  # Clear both, taken back at once
    mean_front, mean_lateral = front.snapshot(), lateral.snapshot()
    assert mean_front.sum() > 1000 and mean_lateral.sum() > 1000
    window.undo()  # the mean body, taken back at once: the stroke before it
    assert front.mask[30, 30] and front.mask.sum() < 500 and lateral.is_empty
    window.redo()
    assert np.array_equal(front.mask, mean_front) and np.array_equal(lateral.mask, mean_lateral)
    wait_settled(qtbot, window)


def test_extras_that_arrive_after_the_masks_were_cleared_are_dropped(qtbot, window):
    """A body's overlays and measurements that come after Clear (the body they are of is gone) are not
    shown: no old outline on the canvases, no ghost to copy, no measurements."""
    start_from_mean(qtbot, window)
    subj = window.subject
    extras = subj.extras
    window.clear_all()
    assert subj.shown is None
    window._on_extras(subj.shown_id, extras)  # as if they had been on their way
    assert subj.extras is None and window.canvases["front"].overlay is None
    assert not window.measurements.values


# ---------------------------------------------------------------- sessions
def test_a_failed_session_save_says_so_and_leaves_the_drawing_unsaved(qtbot, window, predictor, tmp_path):
    front, _ = body_masks(predictor, seed=4)
    window.document("front").set_mask(front)
    window.save_session(str(tmp_path / "no such folder" / "s.smsession"))
    qtbot.waitUntil(lambda: bool(window.errors), timeout=SETTLE_TIMEOUT_MS)
    assert "Save session" in window.errors[-1] or "session" in window.errors[-1].lower(), window.errors
    assert not window._save_versions, "the failed write's entry is dropped"
    assert window._saved_versions != window.saved_state(), "the drawing is not taken as saved"


def test_session_save_and_load(qtbot, make_window, window, predictor, tmp_path):
    front, lateral = body_masks(predictor, seed=4)
    window.document("front").set_mask(front)
    window.document("lateral", "B").set_mask(lateral)
    window.set_radius(11.0)
    path = tmp_path / "s.smsession"
    window.save_session(str(path))
    qtbot.waitUntil(path.exists, timeout=SETTLE_TIMEOUT_MS)

    other = make_window()
    other.document("lateral").set_mask(lateral)  # drawn before: the session holds no lateral mask for A
    other.open_session(str(path))
    qtbot.waitUntil(lambda: not other.document("front").is_empty, timeout=SETTLE_TIMEOUT_MS)
    assert np.array_equal(other.document("front").mask, front)
    assert np.array_equal(other.document("lateral", "B").mask, lateral)
    assert other.document("lateral").is_empty
    assert other.document("front").radius_px == pytest.approx(11.0)
    other.undo()  # loading is one undoable step: both of A's views come back at once
    assert other.document("front").is_empty and np.array_equal(other.document("lateral").mask, lateral)


def test_a_session_of_one_subject_leaves_the_others_drawing_unsaved(qtbot, window, predictor, tmp_path):
    """Opening a file that holds subject A only keeps B's drawing, which no file holds: the window must not take
    the whole drawing as saved (closing would then neither ask nor keep an autosave of B)."""
    from shapemask_studio.core.session import SessionState, SubjectState, save_session

    front, lateral = body_masks(predictor, seed=5)
    window.document("lateral", "B").set_mask(lateral)
    window.document("front").set_mask(front)
    messages = []
    window.statusBar().messageChanged.connect(messages.append)
    path = tmp_path / "a_only.smsession"
    path.write_bytes(save_session(SessionState(subjects={"A": SubjectState(front, lateral, "Subject A")},
                                               active="A", settings={})))
    window.open_session(str(path))
    qtbot.waitUntil(lambda: not window.document("lateral").is_empty, timeout=SETTLE_TIMEOUT_MS)
    assert window._saved_versions != window.saved_state(), "B's drawing is in no file"
    assert any("subject B kept its own masks" in m and "Undo" in m for m in messages), messages
    window.document("lateral", "B").clear()
    window.open_session(str(path))  # (B is empty now: the file holds the whole drawing)
    qtbot.waitUntil(lambda: "session_read" not in window._jobs.values(), timeout=SETTLE_TIMEOUT_MS)
    qtbot.waitUntil(lambda: window._saved_versions == window.saved_state(), timeout=SETTLE_TIMEOUT_MS)
    wait_settled(qtbot, window)


def test_networks_of_the_whole_lateral_layout_get_their_mean_body_and_a_word_on_older_sessions(
        qtbot, make_window, window, predictor, tmp_path):
    """Weights whose lateral masks are the whole side silhouette: "start from the mean body" draws it so,
    sessions record the layout, and a session drawn for the paper's layout opens with a word on it."""
    from shapemask_studio.app.document import resample_mask
    from shapemask_studio.core.inference import Predictor
    from shapemask_studio.core.nets import Branch, BranchArgs, JointArgs, JointMaskNet

    space = predictor.space
    k = space.n_components
    whole = Predictor(space, Branch(BranchArgs(n_out=k)), Branch(BranchArgs(n_out=k)), JointMaskNet(JointArgs(n_out=k)),
                      lateral_layout="whole")
    w = make_window(predictor_loader=lambda: whole)
    qtbot.waitUntil(lambda: bool(w.model_ready or w.model_error), timeout=SETTLE_TIMEOUT_MS)
    assert w.model_ready and w.lateral_layout == "whole"
    start_from_mean(qtbot, w)
    shape = w.doc_shape
    want = resample_mask(whole.renderer.masks(space.mean, out_px=int(max(shape)))[1], shape)
    assert np.array_equal(w.document("lateral").mask, want)
    assert want.sum() > window.space_info.mean_masks["lateral"].sum()  # the arms, which the paper's leaves out

    front, lateral = body_masks(predictor, seed=5)  # drawn in the window of the paper-layout networks
    window.document("front").set_mask(front)
    window.document("lateral").set_mask(lateral)
    path = tmp_path / "paper.smsession"
    window.save_session(str(path))
    qtbot.waitUntil(path.exists, timeout=SETTLE_TIMEOUT_MS)
    from shapemask_studio.core.session import load_session

    assert load_session(path.read_bytes()).settings["lateral_layout"] == window.lateral_layout
    w.open_session(str(path))
    qtbot.waitUntil(lambda: np.array_equal(w.document("front").mask, front), timeout=SETTLE_TIMEOUT_MS)
    assert np.array_equal(w.document("lateral").mask, lateral)  # loaded as drawn, never dropped
    if window.lateral_layout == "paper":
        assert "drawn for the paper lateral layout" in w.statusBar().currentMessage()
    assert w.layout_mismatch({}) == ("paper" if w.lateral_layout != "paper" else None)  # a session from before
    assert w.layout_mismatch({"lateral_layout": "whole"}) is None


def test_a_side_mask_drawn_in_the_papers_layout_gets_its_own_weights_in_the_window(qtbot, window, predictor):
    """The shipped weights read the whole side silhouette and have the paper layout's set beside them: a
    side mask without the arms is read so (the status says it, the ghost and outline are drawn so), and a
    session drawn for the paper's layout opens without a word of redrawing."""
    if "paper" not in predictor.info.get("other_layouts", ()):
        pytest.skip("the shipped weights did not load (random networks): no other layout's weights")
    from shapemask_studio.app.document import resample_mask
    from shapemask_studio.core.masks import MaskRenderer

    space = predictor.space
    paper = MaskRenderer(space.faces, space.parts, lateral_layout="paper")
    shape = window.doc_shape
    v = space.to_vertices(space.sample(1, np.random.default_rng(4), 1.0)[0])
    window.document("front").set_mask(resample_mask(predictor.renderer.masks(v, out_px=shape[0])[0], shape))
    window.document("lateral").set_mask(resample_mask(paper.masks(v, out_px=shape[0])[1], shape))
    wait_settled(qtbot, window)
    subj = window.subject
    assert subj.shown.prediction.lateral_layout == "paper"
    assert window.net_label.text() == "Net: Joint (paper lateral layout)"
    qtbot.waitUntil(lambda: subj.extras is not None, timeout=SETTLE_TIMEOUT_MS)
    assert subj.extras.prediction.lateral_layout == "paper"
    assert subj.extras.prediction.iou["lateral"] > 0.8  # its own side mask drawn as the input is
    assert window.layout_mismatch({"lateral_layout": "paper"}) is None and window.layout_mismatch({}) is None
    # the "Side" box says the layout instead of reading it; sessions keep the choice
    shown = subj.shown_id
    window.layout_combo.setCurrentText("whole")
    qtbot.waitUntil(lambda: subj.shown_id != shown, timeout=SETTLE_TIMEOUT_MS)
    wait_settled(qtbot, window)
    assert subj.shown.prediction.lateral_layout == "whole" and window.net_label.text() == "Net: Joint"
    state = window.session_state()
    assert state.settings["side_layout"] == "whole"
    window.layout_combo.setCurrentText("auto")
    window.apply_session(state)
    assert window.layout_choice == "whole" and window.layout_combo.currentText() == "whole"
    window.layout_combo.setCurrentText("auto")
    wait_settled(qtbot, window)
    assert subj.shown.prediction.lateral_layout == "paper"
    # "Start from the mean body" with the Side box on paper draws the side mask in the paper's layout
    window.layout_combo.setCurrentText("paper")
    start_from_mean(qtbot, window)
    want = resample_mask(paper.masks(space.mean, out_px=shape[0])[1], shape)
    assert np.array_equal(window.document("lateral").mask, want)
    wait_settled(qtbot, window)
    assert subj.shown.prediction.lateral_layout == "paper"
    qtbot.waitUntil(lambda: subj.extras is not None and subj.extras_id == subj.shown_id, timeout=SETTLE_TIMEOUT_MS)
    assert subj.extras.prediction.iou["lateral"] > 0.8
    # a frontal mask alone with the Side box on paper: the side ghost ("Use ghost" takes it) is in that layout
    from shapemask_studio.core.inference import IOU_RENDER_ROWS

    window.document("lateral").clear()
    wait_settled(qtbot, window)
    own = subj.extras.prediction
    assert "lateral" not in own.inputs
    assert np.array_equal(own.masks["lateral"], paper.view_mask(own.vertices, "lateral", IOU_RENDER_ROWS))
    window.layout_combo.setCurrentText("auto")
    wait_settled(qtbot, window)
    own = subj.extras.prediction
    assert np.array_equal(own.masks["lateral"], predictor.renderer.view_mask(own.vertices, "lateral", IOU_RENDER_ROWS))


def test_the_mean_body_asked_for_while_the_networks_load_comes_as_they_read_it(qtbot, make_window, predictor):
    """"Start from the mean body" before the networks have loaded waits for them: the side mask is then
    drawn in their lateral layout, not the body space's (the paper's); masks drawn meanwhile are kept."""
    import threading

    from shapemask_studio.app.document import resample_mask
    from shapemask_studio.core.inference import Predictor
    from shapemask_studio.core.nets import Branch, BranchArgs, JointArgs, JointMaskNet

    space = predictor.space
    k = space.n_components
    whole = Predictor(space, Branch(BranchArgs(n_out=k)), Branch(BranchArgs(n_out=k)), JointMaskNet(JointArgs(n_out=k)),
                      lateral_layout="whole")
    for edit in (False, True):
        release = threading.Event()
        w = make_window(predictor_loader=lambda: release.wait(30) and whole)
        qtbot.waitUntil(lambda: w.space_info is not None, timeout=SETTLE_TIMEOUT_MS)
        assert not w.model_ready
        w.start_from_mean()
        assert w.document("lateral").is_empty and "once the networks have loaded" in w.statusBar().currentMessage()
        if edit:
            front, _ = body_masks(predictor, seed=3)
            w.document("front").set_mask(front)
        release.set()
        wait_settled(qtbot, w)
        assert w.model_ready and w.lateral_layout == "whole"
        if edit:  # the user's mask stays, and nothing is put beside it
            assert np.array_equal(w.document("front").mask, front) and w.document("lateral").is_empty
            assert "the masks changed meanwhile" in w.statusBar().currentMessage()
        else:
            want = resample_mask(whole.renderer.masks(space.mean, out_px=int(max(w.doc_shape)))[1], w.doc_shape)
            assert np.array_equal(w.document("lateral").mask, want)
            assert want.sum() > w.space_info.mean_masks["lateral"].sum()  # not the body space's paper layout


@pytest.mark.parametrize("content", [b"", b"not a zip at all", b"PK\x03\x04broken"])
def test_bad_session_file_gives_message(qtbot, window, predictor, tmp_path, content):
    front, _ = body_masks(predictor)
    window.document("front").set_mask(front)
    path = tmp_path / "bad.smsession"
    path.write_bytes(content)
    n = len(window.errors)
    window.open_session(str(path))
    qtbot.waitUntil(lambda: len(window.errors) > n, timeout=SETTLE_TIMEOUT_MS)
    assert "session" in window.errors[-1].lower()
    assert "bad.smsession" in window.errors[-1], "the message names the file"
    assert np.array_equal(window.document("front").mask, front)  # the drawing is kept
    assert window.isVisible()


def test_autosave_and_recovery(qtbot, make_window, predictor, autosave_dir):
    w = make_window()
    front, lateral = body_masks(predictor, seed=8)
    w.document("front").set_mask(front)
    w.document("lateral").set_mask(lateral)
    w.close()  # closing flushes the autosave at once
    assert (autosave_dir / "autosave.smsession").exists()
    again = make_window(recovery="restore")
    assert np.array_equal(again.document("front").mask, front)
    assert np.array_equal(again.document("lateral").mask, lateral)


def test_an_autosave_still_queued_at_close_is_written(qtbot, make_window, predictor, autosave_dir):
    """An autosave handed to the worker but not yet run (it waits behind a long job) is dropped when the
    worker shuts down: closing must write the drawing itself."""
    w = make_window()
    w.worker.write_session = lambda *args, **kwargs: 10 ** 9  # queued, never run
    front, lateral = body_masks(predictor, seed=8)
    w.document("front").set_mask(front)
    w.document("lateral").set_mask(lateral)
    w.autosave_now()  # "handed to the worker": the drawing now counts as saved
    path = autosave_dir / "autosave.smsession"
    assert not path.exists()
    w.close()
    from shapemask_studio.core.session import load_session

    state = load_session(path.read_bytes())
    assert np.array_equal(state.subjects["A"].front, w.document("front").mask)


def test_a_save_waiting_behind_a_long_job_is_written_at_close_or_the_window_stays(qtbot, make_window, predictor,
                                                                                    tmp_path):
    """Closing while a long write holds the files' lane (a large export): a session the user saved meanwhile is
    written, not dropped; one that cannot be written keeps the window open, with the drawing, to try again."""
    import threading

    from shapemask_studio.app.workers import FILES

    w = make_window()
    started, go = threading.Event(), threading.Event()

    def long_job(ctx):
        started.set()
        go.wait(20)

    front, lateral = body_masks(predictor, seed=8)
    w.document("front").set_mask(front)
    w.document("lateral").set_mask(lateral)
    w.worker._submit("export", long_job, lane=FILES)
    assert started.wait(10)
    bad = tmp_path / "no such folder" / "s.smsession"
    w.save_session(str(bad))
    w.close()
    assert w.isVisible() and not bad.exists()
    assert "Not written" in w.errors[-1] and "Save session" in w.errors[-1]
    assert np.array_equal(w.document("front").mask, front)
    good = tmp_path / "s.smsession"
    w.save_session(str(good))
    w.close()
    go.set()
    assert not w.isVisible()
    from shapemask_studio.core.session import load_session

    assert np.array_equal(load_session(good.read_bytes()).subjects["A"].front, front)


def test_a_drawing_saved_as_it_is_leaves_nothing_to_recover_and_a_later_change_does(qtbot, make_window, predictor,
                                                                                    autosave_dir, tmp_path):
    path = autosave_dir / "autosave.smsession"
    front, lateral = body_masks(predictor, seed=8)
    for change_after_saving in (False, True):
        w = make_window()
        w.document("front").set_mask(front)
        w.autosave_now(sync=True)
        assert path.exists()
        w.save_session(str(tmp_path / "mine.smsession"))
        qtbot.waitUntil(lambda: "Session saved" in w.statusBar().currentMessage(), timeout=SETTLE_TIMEOUT_MS)
        if change_after_saving:
            w.document("lateral").set_mask(lateral)
        w.close()
        assert path.exists() is change_after_saving  # saved as it is: the next start has nothing to ask about
        if change_after_saving:
            from shapemask_studio.core.session import load_session

            assert np.array_equal(load_session(path.read_bytes()).subjects["A"].lateral, lateral)


def test_autosave_waits_for_a_pause_then_saves(qtbot, make_window, predictor, autosave_dir):
    """(That a user who never pauses is saved all the same: the next test.)"""
    from shapemask_studio.app.main_window import AUTOSAVE_DELAY_MS

    w = make_window()
    front, _ = body_masks(predictor)
    w.document("front").set_mask(front)
    path = autosave_dir / "autosave.smsession"
    qtbot.wait(AUTOSAVE_DELAY_MS // 2)
    assert not path.exists(), "saved before the pause it waits for"
    qtbot.waitUntil(path.exists, timeout=15_000)


def test_autosave_comes_at_the_latest_30_s_after_the_first_change(qtbot, make_window, predictor, autosave_dir):
    """A user who never pauses 2 s is still autosaved: once the first change not saved is older than
    AUTOSAVE_MAX_WAIT_S, a change no longer puts the autosave off."""
    import time

    def wait_s(seconds):  # (by the clock: an event loop that something quits returns early from qtbot.wait)
        t = time.monotonic()
        qtbot.waitUntil(lambda: time.monotonic() - t >= seconds, timeout=int(seconds * 1000) + 5000)

    w = make_window()
    front, lateral = body_masks(predictor)
    w.document("front").set_mask(front)
    assert w._autosave_timer.isActive()
    wait_s(0.6)
    w.document("lateral").set_mask(lateral)  # within 30 s of the first change: put off again
    assert w._autosave_timer.remainingTime() > 1500  # (not put off: 1400 at most)
    wait_s(0.6)
    w._dirty_since = time.monotonic() - 31.0  # as if the user had painted on for 31 s
    w.document("lateral").clear()
    assert 0 <= w._autosave_timer.remainingTime() < 1500  # not put off: it fires when first set


def test_an_autosave_that_cannot_be_restored_is_set_aside(qtbot, make_window, predictor, autosave_dir, monkeypatch):
    from shapemask_studio.app.main_window import MainWindow

    w = make_window()
    w.document("front").set_mask(body_masks(predictor)[0])
    w.close()
    assert (autosave_dir / "autosave.smsession").exists()

    def refuse(self, state):
        raise ShapeMaskError("this session's subjects are not A and B")

    monkeypatch.setattr(MainWindow, "apply_session", refuse)
    again = make_window(recovery="restore")  # the app starts, empty, and says why
    assert again.document("front").is_empty
    assert any("could not be restored" in e for e in again.errors)
    assert len(list(autosave_dir.glob("autosave.unread-*.smsession"))) == 1


def test_a_second_window_neither_autosaves_over_the_first_nor_offers_its_drawing(qtbot, make_window, predictor,
                                                                                 autosave_dir):
    first = make_window()
    front, _ = body_masks(predictor)
    first.document("front").set_mask(front)
    first.autosave_now(sync=True)
    second = make_window(recovery="restore")
    assert second.autosave_path is None and second.document("front").is_empty  # the first's live drawing stays its own
    assert "does not autosave" in second.statusBar().currentMessage()
    second.document("front").set_mask(front[:, ::-1].copy())
    second.close()
    _close_answer(second, "Discard")  # (its drawing is in no file: the close asked first)
    assert not second.isVisible()
    from shapemask_studio.core.session import load_session

    state = load_session((autosave_dir / "autosave.smsession").read_bytes())
    assert np.array_equal(state.subjects["A"].front, front)  # not written over
    first.close()
    third = make_window(recovery="restore")  # the first closed: the autosave is free again
    assert third.autosave_path is not None and np.array_equal(third.document("front").mask, front)


def test_corrupt_autosave_is_set_aside(qtbot, make_window, autosave_dir):
    autosave_dir.mkdir(parents=True)
    (autosave_dir / "autosave.smsession").write_bytes(b"garbage")
    w = make_window(recovery="restore")
    assert any("autosave" in e for e in w.errors)
    assert len(list(autosave_dir.glob("autosave.unread-*.smsession"))) == 1


def test_an_autosave_no_app_could_read_is_set_aside_and_the_app_starts(qtbot, make_window, autosave_dir):
    """An autosave whose header holds what Python cannot convert (a reference of an integer past a float's
    range, a setting of one) does not stop the app at every start: it is set aside, under a name that does not
    write over one set aside before."""
    from shapemask_studio.core.session import SessionState, SubjectState, save_session

    m = np.zeros((256, 256), bool)
    m[60:200, 100:150] = True
    path = autosave_dir / "autosave.smsession"
    autosave_dir.mkdir(parents=True)
    for bad in ({"reference_coeffs": [10 ** 400]}, {"settings": {"radius_px": 10 ** 400, "lateral_layout": []}}):
        data = save_session(SessionState({"A": SubjectState(m, m)}))
        header = json.loads(zipfile.ZipFile(io.BytesIO(data)).read("session.json"))
        header.update(bad)
        out = io.BytesIO()
        with zipfile.ZipFile(io.BytesIO(data)) as src, zipfile.ZipFile(out, "w") as dst:
            for name in src.namelist():
                dst.writestr(name, json.dumps(header) if name == "session.json" else src.read(name))
        path.write_bytes(out.getvalue())
        w = make_window(recovery="restore")
        if "settings" in bad:  # what no setting can be is left out; the masks come in
            assert np.array_equal(w.document("front").mask, m) and not w.errors, w.errors
        else:
            assert w.document("front").is_empty and any("could not be read" in e for e in w.errors)
        w.close()
    assert len(list(autosave_dir.glob("autosave.unread-*.smsession"))) == 1


def test_a_restored_autosave_that_loses_something_is_kept_first(qtbot, make_window, autosave_dir):
    """An autosave holding a subject this app has not (a newer app's), or masks of another size, is restored as
    far as this app can, and the file as it was is kept beside it before the next autosave writes over it."""
    from shapemask_studio.core.session import SessionState, SubjectState, load_session, save_session

    m = np.zeros((128, 128), bool)
    m[30:100, 50:75] = True
    data = save_session(SessionState({n: SubjectState(m, m) for n in ("A", "B", "C")}))
    autosave_dir.mkdir(parents=True)
    (autosave_dir / "autosave.smsession").write_bytes(data)
    w = make_window(recovery="restore")
    assert w.document("front").mask.any()
    message = w.errors[-1]
    assert "subjects C left out" in message and "128x128 px masks resampled" in message, message
    kept = list(autosave_dir.glob("autosave.restored-*.smsession"))
    assert len(kept) == 1 and kept[0].read_bytes() == data and kept[0].name in message
    assert set(load_session(kept[0].read_bytes()).subjects) == {"A", "B", "C"}


def test_a_name_typed_without_its_suffix_is_not_written_over_unasked(qtbot, window, tmp_path, monkeypatch):
    """The file dialog checks the name typed ("work"), not the one written ("work.smsession"): replacing that
    one is asked here."""
    from PySide6.QtWidgets import QFileDialog, QMessageBox

    existing = tmp_path / "work.smsession"
    existing.write_bytes(b"the user's other session")
    monkeypatch.setattr(QFileDialog, "getSaveFileName", lambda *a, **k: (str(tmp_path / "work"), ""))
    asked = []
    monkeypatch.setattr(QMessageBox, "question",
                        lambda *a, **k: (asked.append(a[2]), QMessageBox.StandardButton.No)[1])
    assert window.save_session() is None
    assert asked and "work.smsession already exists" in asked[0]
    assert existing.read_bytes() == b"the user's other session"
    monkeypatch.setattr(QMessageBox, "question", lambda *a, **k: QMessageBox.StandardButton.Yes)
    assert window.save_session() is not None
    wait_settled(qtbot, window)
    qtbot.waitUntil(lambda: existing.read_bytes() != b"the user's other session", timeout=SETTLE_TIMEOUT_MS)
    assert window._ask_save("Export", "OBJ (*.obj)", "", ".obj") == str(tmp_path / "work.obj")  # (none there)


# ------------------------------------------------------------------ errors
def test_missing_weights_gives_message_and_painting_works(qtbot, make_window):
    def missing():
        raise ShapeMaskError("weights file not found: /nowhere/frontal.pt")

    w = make_window(predictor_loader=missing)
    qtbot.waitUntil(lambda: bool(w.model_error), timeout=SETTLE_TIMEOUT_MS)
    assert "weights file not found" in w.errors[-1]
    assert w.body_view.message.isVisible()
    drag(w.canvases["front"], [(60, 60), (80, 90)])
    assert not w.document("front").is_empty
    wait_settled(qtbot, w)


def test_bad_mask_image_gives_message(qtbot, window, tmp_path):
    bad = tmp_path / "x.png"
    bad.write_bytes(b"\x89PNG garbage")
    n = len(window.errors)
    window.load_mask_image("front", str(bad))
    qtbot.waitUntil(lambda: len(window.errors) > n, timeout=SETTLE_TIMEOUT_MS)
    assert "decode" in window.errors[-1]
    black = tmp_path / "black.png"  # an image that reads, of no body: the message names the file too
    from PIL import Image

    Image.fromarray(np.zeros((64, 64), np.uint8)).save(black)
    window.load_mask_image("front", str(black))
    qtbot.waitUntil(lambda: len(window.errors) > n + 1, timeout=SETTLE_TIMEOUT_MS)
    assert "black.png" in window.errors[-1] and "empty" in window.errors[-1], window.errors[-1]
    assert window.document("front").is_empty


def test_a_mirrored_lateral_mask_file_is_named_as_such(qtbot, window, predictor, tmp_path):
    """A lateral mask image facing image-right (a common mistake): the status bar says it seems mirrored, with
    the IoU the body would reach. Masks that fit say nothing."""
    from shapemask_studio.core.inference import Predictor

    try:
        Predictor.load()
    except ShapeMaskError:
        pytest.skip("the shipped weights do not load here (an untrained net matches nothing)")
    front, lateral = body_masks(predictor, seed=3)
    for name, m in (("f.png", front), ("l.png", lateral[:, ::-1])):
        cv2.imwrite(str(tmp_path / name), m.astype(np.uint8) * 255)
    window.load_mask_image("front", str(tmp_path / "f.png"))
    window.load_mask_image("lateral", str(tmp_path / "l.png"))
    qtbot.waitUntil(lambda: any("seems the lateral mask is mirrored" in e for e in window.errors),
                    timeout=SETTLE_TIMEOUT_MS)
    n = len(window.errors)
    cv2.imwrite(str(tmp_path / "l.png"), lateral.astype(np.uint8) * 255)
    window.load_mask_image("lateral", str(tmp_path / "l.png"))
    wait_settled(qtbot, window)
    qtbot.wait(300)
    assert len(window.errors) == n, window.errors[n:]


def test_scribble_is_reported_not_reconstructed(qtbot, window):
    drag(window.canvases["front"], [(100, 100), (104, 104)])
    wait_settled(qtbot, window)
    assert window.subject.error  # e.g. "front mask does not look like a standing body"
    assert window.subject.shown is None


def test_a_failed_prediction_is_shown_with_its_own_subject(qtbot, window):
    drag(window.canvases["front"], [(100, 100), (104, 104)])  # a scribble: A's prediction fails
    wait_settled(qtbot, window)
    error = window.subject.error
    assert error and window.body_view.message.text() == error
    window.subjects_panel.select("B")
    assert window.body_view.message.text() == "", "B (nothing drawn) does not carry A's error"
    window.subjects_panel.select("A")
    assert window.body_view.message.text() == error, "A's error is shown again with A"


def test_screenshot_composes_the_3d_view(qtbot, window):
    start_from_mean(qtbot, window)
    image = window.grab_window()
    assert image.width() == window.width() and image.height() == window.height()
    c = window.body_view.plotter.interactor
    centre = c.mapTo(window, c.rect().center())
    colour = image.pixelColor(centre)
    from PySide6.QtGui import QColor

    from shapemask_studio.app.view3d import BACKGROUND

    background = QColor(BACKGROUND)
    assert (colour.red(), colour.green(), colour.blue()) != (0, 0, 0)  # (the view, not a black hole in the window)
    # the body, not the view's background (the mean body stands at the view's centre)
    assert abs(colour.red() - background.red()) + abs(colour.green() - background.green()) > 60, colour.name()


# ------------------------------------------------------------------ refine
def test_refine_with_progress(qtbot, window, predictor, monkeypatch):
    import functools

    from shapemask_studio.core import refine as refine_module

    # The gate (RefineConfig.min_start_iou) was tuned on the paper's lateral layout; the whole side
    # silhouette's thin arms keep even a clean mask's IoU under it, so that this test of the plumbing
    # (progress, buttons, a record of the steps) opens it.
    monkeypatch.setattr(refine_module, "refine", functools.partial(refine_module.refine,
                                                                   config=RefineConfig(min_start_iou=0.9)))
    draw_body(qtbot, window, predictor)  # the mean body: its predicted body passes that gate
    progress = []
    window.worker.progress.connect(lambda job, f, msg: progress.append(f))
    window.refine()
    assert window.refine_panel.cancel_button.isEnabled()
    qtbot.waitUntil(lambda: window._refine_job is None, timeout=SETTLE_TIMEOUT_MS)
    assert not window.errors, window.errors
    assert progress and max(progress) == pytest.approx(1.0)
    assert window.refine_panel.refine_button.isEnabled()
    record = window.subject.shown.prediction.repairs["refine"][0]
    assert record["stopped_early"] != "noisy masks" and record["iterations"] > 0, record


def test_a_body_under_the_gate_is_not_refined_and_the_user_is_told(qtbot, window, predictor):
    """(The gate itself, and the body refinement keeps, are tested in tests/core/test_refine.py.)"""
    pytest.importorskip("shapemask_studio.core.refine")
    draw_body(qtbot, window, predictor, seed=3)
    before = window.subject.shown
    if np.mean(list(window.subject.extras.prediction.iou.values())) >= RefineConfig().min_start_iou:  # (extras: IoU)
        pytest.skip("these networks' body passes the gate")
    messages = []
    window.statusBar().messageChanged.connect(messages.append)
    window.refine()
    qtbot.waitUntil(lambda: window._refine_job is None, timeout=SETTLE_TIMEOUT_MS)
    record = window.subject.shown.prediction.repairs["refine"][0]
    assert record["stopped_early"] == "noisy masks" and record["iterations"] == 0
    np.testing.assert_array_equal(window.subject.shown.prediction.coeffs, before.prediction.coeffs)
    assert any(m.startswith("Not refined") for m in messages), messages


def test_refine_and_export_refuse_a_body_of_earlier_masks(qtbot, window, predictor, tmp_path):
    draw_body(qtbot, window, predictor)
    messages = []
    window.statusBar().messageChanged.connect(messages.append)
    window.subject.error = "lateral mask is empty"  # the masks' latest prediction failed: the older body stays
    window.refine()
    assert window._refine_job is None and any("not up to date" in m for m in messages), messages
    n = len(window.errors)
    assert window.export("obj", str(tmp_path / "b.obj")) is None
    assert len(window.errors) == n + 1 and "earlier masks" in window.errors[-1]
    assert not (tmp_path / "b.obj").exists()


def test_refine_and_export_wait_for_the_body_of_another_net(qtbot, window, predictor, tmp_path):
    """After a change of net (or layout, scan, session) the body shown is an older one until the new one
    arrives: refining or exporting it then would give the old net's body (and the new one would be dropped as
    older than the refinement)."""
    draw_body(qtbot, window, predictor)
    messages = []
    window.statusBar().messageChanged.connect(messages.append)
    window.set_net("frontal")  # (its body arrives through the event loop: not before the calls below)
    window.refine()
    assert window._refine_job is None and any("not up to date" in m for m in messages), messages
    assert window.export("obj", str(tmp_path / "b.obj")) is None and "earlier masks" in window.errors[-1]
    wait_settled(qtbot, window)
    assert window.subject.shown.prediction.net == "frontal"
    job = window.export("obj", str(tmp_path / "b.obj"))
    assert job is not None
    qtbot.waitUntil(lambda: (tmp_path / "b.obj").exists(), timeout=SETTLE_TIMEOUT_MS)
    assert "net frontal" in (tmp_path / "b.obj").read_text()[:300]


def test_a_failure_in_what_follows_the_body_does_not_fail_the_body(qtbot, window, predictor, tmp_path, monkeypatch):
    """The overlays, error maps and measurements failing (a bug, a library's error) leave the body shown and
    exportable, and say so; they do not make it the subject's failed prediction."""
    from shapemask_studio.app import workers

    def broken(*args, **kwargs):
        raise RuntimeError("overlay bug")

    monkeypatch.setattr(workers, "_extras", broken)
    draw_body(qtbot, window, predictor)  # (waits until settled: a body whose extras failed is settled)
    subj = window.subject
    assert subj.shown is not None and subj.error == "" and subj.extras is None
    assert "could not be made: RuntimeError: overlay bug" in window.errors[-1]
    assert window.export("obj", str(tmp_path / "b.obj")) is not None
    qtbot.waitUntil(lambda: (tmp_path / "b.obj").exists(), timeout=SETTLE_TIMEOUT_MS)
    monkeypatch.undo()
    drag(window.canvases["front"], [(40, 40), (40, 44)])
    wait_settled(qtbot, window)
    assert subj.extras is not None and subj.extras_error == "", "the next body's extras are made again"


def test_refine_cancel_keeps_the_body(qtbot, window, predictor):
    pytest.importorskip("shapemask_studio.core.refine")
    draw_body(qtbot, window, predictor)
    shown = window.subject.shown
    window.refine()
    window.cancel_refine()
    qtbot.waitUntil(lambda: window._refine_job is None, timeout=SETTLE_TIMEOUT_MS)
    assert window.subject.shown is shown
    assert window.refine_panel.refine_button.isEnabled()


def test_refine_cancelled_midway_keeps_the_best_body_so_far(qtbot, window, predictor, monkeypatch):
    """Cancelled after some steps, a refinement that has found a better body delivers it, and says it stopped.
    (LateralNet's body of the mean body's masks, which fits the frontal mask at IoU 0.90, is one that
    refinement makes better within a few steps; the gate is opened to 0.9 for it.)"""
    import functools

    from shapemask_studio.core import refine as refine_module

    # (no time budget: the cancel, not the clock of a loaded machine, stops it)
    monkeypatch.setattr(refine_module, "refine", functools.partial(
        refine_module.refine, config=RefineConfig(min_start_iou=0.9, max_seconds=0)))
    draw_body(qtbot, window, predictor)
    window.set_net("lateral")
    wait_settled(qtbot, window)
    before = window.subject.shown
    assert before.prediction.net == "lateral"
    window.worker.progress.connect(lambda job, f, msg: msg.startswith("refining 8/") and window.cancel_refine())
    window.refine()
    qtbot.waitUntil(lambda: window._refine_job is None, timeout=SETTLE_TIMEOUT_MS)
    assert not window.errors, window.errors
    shown = window.subject.shown
    assert shown is not before, "the better body found before the cancel is delivered"
    record = shown.prediction.repairs["refine"][0]
    assert record["cancelled"] and record["kept"] == "refined" and 8 <= record["iterations"] < 60, record
    assert not np.array_equal(shown.prediction.coeffs, before.prediction.coeffs)
    assert "stopped" in window.refine_panel.bar.format()


def test_a_refinement_of_one_subject_is_said_to_the_other_and_cancelled_by_clearing(qtbot, window, predictor):
    """Refine on B while A's body is being refined says why nothing starts; clearing A's masks cancels A's
    refinement (it fits masks that are gone), and the panel does not call its result kept."""
    pytest.importorskip("shapemask_studio.core.refine")
    draw_body(qtbot, window, predictor)
    window.subjects_panel.select("B")
    draw_body(qtbot, window, predictor, seed=2)
    window.subjects_panel.select("A")
    cancelled = []
    cancel = window.worker.cancel
    window.worker.cancel = lambda job: (cancelled.append(job), cancel(job))
    window.refine()
    job = window._refine_job
    assert job is not None
    messages = []
    window.statusBar().messageChanged.connect(messages.append)
    window.subjects_panel.select("B")
    window.refine()
    assert window._refine_job == job and any("Subject A's body is being refined" in m for m in messages), messages
    window.subjects_panel.select("A")
    window.clear_all()
    assert job in cancelled
    qtbot.waitUntil(lambda: window._refine_job is None, timeout=SETTLE_TIMEOUT_MS)
    assert "kept" not in window.refine_panel.bar.format()
    wait_settled(qtbot, window)


def test_refine_when_i_pause(qtbot, window, predictor, monkeypatch):
    """With "Refine when I pause" the body is refined once the user pauses, once per drawing;
    the next stroke cancels a refinement still running and its own body is refined in turn. (The gate is
    opened to 0.9, which the mean body's passes, so that the pause's refinement takes its steps.)"""
    import functools

    from shapemask_studio.app.main_window import AUTO_REFINE_PAUSE_MS
    from shapemask_studio.core import refine as refine_module

    monkeypatch.setattr(refine_module, "refine", functools.partial(refine_module.refine,
                                                                   config=RefineConfig(min_start_iou=0.9)))
    window.refine_panel.auto.setChecked(True)
    draw_body(qtbot, window, predictor)  # settled: the pause's refinement has run too
    assert not window.errors, window.errors
    subj = window.subject
    first = subj.shown
    assert "refine" in first.prediction.repairs and first.versions == subj.versions()
    assert first.prediction.repairs["refine"][0]["iterations"] > 0, first.prediction.repairs["refine"]
    qtbot.wait(2 * AUTO_REFINE_PAUSE_MS)
    assert subj.shown is first and window._refine_job is None  # not refined again

    cancels, started = [], []
    cancel, start = window.worker.cancel, window.worker.refine
    window.worker.cancel = lambda job: cancels.append(job) or cancel(job)
    window.worker.refine = lambda *a, **k: started.append(start(*a, **k)) or started[-1]
    drag(window.canvases["front"], [(100, 60), (120, 60)])
    qtbot.waitUntil(lambda: bool(started), timeout=SETTLE_TIMEOUT_MS)  # (it may end before the next poll)
    running = started[-1]
    drag(window.canvases["front"], [(100, 190), (120, 190)])
    if window._refine_job == running:  # still running when the stroke began (it takes up to a second)
        assert running in cancels
    wait_settled(qtbot, window)
    assert not window.errors, window.errors
    last = subj.shown
    assert "refine" in last.prediction.repairs and last.versions == subj.versions()

    window.refine_panel.auto.setChecked(False)
    drag(window.canvases["front"], [(100, 70), (120, 70)])
    wait_settled(qtbot, window)
    assert "refine" not in subj.shown.prediction.repairs


# -------------------------------------------------------------- drag & drop
def test_drop_mask_images(qtbot, window, predictor, tmp_path):
    import cv2
    from PySide6.QtCore import QMimeData, QPoint, QUrl
    from PySide6.QtGui import QDropEvent

    front, lateral = body_masks(predictor, seed=6)
    paths = []
    for name, m in (("a_front.png", front), ("b_lateral.png", lateral)):
        cv2.imwrite(str(tmp_path / name), m.astype(np.uint8) * 255)
        paths.append(tmp_path / name)
    mime = QMimeData()
    mime.setUrls([QUrl.fromLocalFile(str(p)) for p in paths])
    canvas = window.canvases["front"]
    ev = QDropEvent(QPoint(50, 50).toPointF(), Qt.DropAction.CopyAction, mime, Qt.MouseButton.NoButton,
                    Qt.KeyboardModifier.NoModifier)
    canvas.dropEvent(ev)  # the handler itself: Qt delivers synthetic drops only after a real drag
    assert ev.isAccepted()
    qtbot.waitUntil(lambda: bool(not window.document("lateral").is_empty or window.errors), timeout=SETTLE_TIMEOUT_MS)
    assert not window.errors, window.errors
    assert not window.document("front").is_empty
    (tmp_path / "notes.txt").write_text("x")
    window._on_files_dropped("front", [str(tmp_path / "notes.txt")])
    assert "Cannot open" in window.errors[-1]


# -------------------------------------------------------------- command line
# ------------------------------------------------------------- closing
def _close_answer(window, button):
    from PySide6.QtWidgets import QMessageBox

    box = window._close_box
    assert box is not None and box.isVisible(), "the close asks first"
    box.button(getattr(QMessageBox.StandardButton, button)).click()


def test_closing_a_window_that_does_not_autosave_asks_before_losing_the_drawing(qtbot, make_window, predictor,
                                                                                  tmp_path, monkeypatch):
    """A second window (the first holds the autosave) keeps its drawing in no file: closing it asks. Cancel
    keeps it open; Save writes a session and then closes; Discard closes."""
    make_window()
    second = make_window()
    assert second.autosave_path is None
    front, lateral = body_masks(predictor, seed=5)
    second.document("front").set_mask(front)
    second.close()
    assert second.isVisible()
    assert "does not autosave" in second._close_box.text()
    _close_answer(second, "Cancel")
    assert second.isVisible() and np.array_equal(second.document("front").mask, front)

    path = tmp_path / "kept.smsession"
    monkeypatch.setattr(second, "_ask_save", lambda *a: str(path))
    second.close()
    _close_answer(second, "Save")
    qtbot.waitUntil(lambda: not second.isVisible(), timeout=SETTLE_TIMEOUT_MS)
    from shapemask_studio.core.session import load_session

    assert np.array_equal(load_session(path.read_bytes()).subjects["A"].front, front)

    third = make_window()
    third.document("lateral").set_mask(lateral)
    third.close()
    _close_answer(third, "Discard")
    assert not third.isVisible()


def test_closing_when_the_autosave_cannot_be_written_asks_first(qtbot, window, predictor):
    front, _ = body_masks(predictor, seed=6)
    window.document("front").set_mask(front)
    window.autosave_path.unlink(missing_ok=True)
    window.autosave_path.mkdir(parents=True)  # a folder where the file goes: every write fails
    window.close()
    assert window.isVisible() and "autosave could not be written" in window._close_box.text()
    _close_answer(window, "Discard")
    assert not window.isVisible()


def test_closing_an_empty_or_autosaved_window_does_not_ask(qtbot, make_window, predictor):
    empty = make_window()
    empty.close()
    assert not empty.isVisible()
    drawn = make_window()  # (the first has gone: this one autosaves)
    assert drawn.autosave_path is not None
    drawn.document("front").set_mask(body_masks(predictor, seed=7)[0])
    drawn.close()
    assert not drawn.isVisible() and drawn.autosave_path.exists()


# ----------------------------------------------------- session leftovers
def _import_mean_body_scan(qtbot, window, predictor, tmp_path):
    """The mean body, 175 cm tall, imported as a scan (``scan.obj``), and the window settled."""
    from shapemask_studio.core.export import to_canonical, to_obj

    space = predictor.space
    scan = tmp_path / "scan.obj"
    scan.write_text(to_obj(to_canonical(space.mean, 175.0), space.faces))
    window.import_scan(str(scan))
    qtbot.waitUntil(lambda: bool(window.scan is not None or window.errors), timeout=SETTLE_TIMEOUT_MS)
    wait_settled(qtbot, window)


def test_opening_a_session_drops_the_scan_and_a_reference_it_does_not_hold(qtbot, window, predictor, tmp_path):
    _import_mean_body_scan(qtbot, window, predictor, tmp_path)
    window.pin_reference()
    assert window.scan is not None and window.reference_coeffs is not None
    path = tmp_path / "other.smsession"
    from shapemask_studio.core.session import SessionState, SubjectState, save_session

    front, lateral = body_masks(predictor, seed=9)
    path.write_bytes(save_session(SessionState(subjects={"A": SubjectState(front, lateral, "Subject A")},
                                               active="A", settings={})))
    window.open_session(str(path))
    qtbot.waitUntil(lambda: np.array_equal(window.document("front").mask, front), timeout=SETTLE_TIMEOUT_MS)
    wait_settled(qtbot, window)
    assert window.scan is None and window.reference_coeffs is None and window.reference_vertices is None
    assert window.subject.shown.frame != "scan" and window.effective_heatmap() == "silhouette"
    radius = window.document("front").radius_px
    window._apply_settings({"radius_px": float("nan")})  # (json reads NaN in a hand-edited session file)
    assert window.document("front").radius_px == radius, "a NaN radius is ignored"
    drag(window.canvases["front"], [(20, 20), (20, 30)])  # and painting works
    assert window.document("front").mask[20, 25]




def _event_loops_run() -> None:
    """Event loops still run after main(): it left no Quit event posted. One left over, taken by the events
    processed between two tests (outside any event loop), made every later event loop end at once: no timer
    fired in the tests that followed."""
    from PySide6.QtCore import QEventLoop, QTimer
    from PySide6.QtWidgets import QApplication

    QApplication.processEvents()  # (as pytest-qt does after each test)
    loop = QEventLoop()
    QTimer.singleShot(10, loop.quit)
    assert loop.exec() == 0, "the event loop ended before it ran (-1): a Quit event was left over"


def test_screenshot_command(qtbot, predictor, tmp_path, monkeypatch):
    import sys

    import cv2
    from PySide6.QtGui import QImage

    from shapemask_studio.app.__main__ import main
    from shapemask_studio.core.inference import Predictor

    try:
        Predictor.load()
    except ShapeMaskError:
        pytest.skip("the shipped weights do not load here")
    monkeypatch.setattr(sys, "excepthook", sys.excepthook)
    front, lateral = body_masks(predictor, seed=9)
    for name, m in (("f.png", front), ("l.png", lateral)):
        cv2.imwrite(str(tmp_path / name), m.astype(np.uint8) * 255)
    out = tmp_path / "shot.png"
    from shapemask_studio.app.main_window import MainWindow

    grabbed, grab = [], MainWindow.grab_window

    def grab_and_look(self):  # what the window holds when the screenshot is taken
        subj = self.subject
        grabbed.append((subj.shown is not None and subj.body_is_current(), subj.extras is not None,
                        not subj.docs["front"].is_empty and not subj.docs["lateral"].is_empty))
        return grab(self)

    monkeypatch.setattr(MainWindow, "grab_window", grab_and_look)
    rc = main(["--front", str(tmp_path / "f.png"), "--lateral", str(tmp_path / "l.png"), "--screenshot", str(out),
               "--size", "1200x800"])
    assert rc == 0
    image = QImage(str(out))
    assert (image.width(), image.height()) == (1200, 800)
    assert grabbed == [(True, True, True)], "the masks, their body and its overlays are in the screenshot"
    _event_loops_run()


def test_swap_command_shows_the_swapped_bodies_or_says_what_is_missing(qtbot, predictor, tmp_path, monkeypatch,
                                                                      capsys):
    import sys

    import cv2

    from shapemask_studio.app.__main__ import main
    from shapemask_studio.app.main_window import MainWindow
    from shapemask_studio.core.inference import Predictor

    try:
        Predictor.load()
    except ShapeMaskError:
        pytest.skip("the shipped weights do not load here")
    monkeypatch.setattr(sys, "excepthook", sys.excepthook)
    files = {}
    for name, seed in (("a", 9), ("b", 11)):
        for view, m in zip(("f", "l"), body_masks(predictor, seed=seed)):
            files[name + view] = str(tmp_path / f"{name}{view}.png")
            cv2.imwrite(files[name + view], m.astype(np.uint8) * 255)
    shown = []
    on_swap = MainWindow._on_swap

    def record(self, job_id, result):
        on_swap(self, job_id, result)
        shown.append((self.body_view.comparing, {k: v.vertices.copy() for k, v in result.items()}))

    monkeypatch.setattr(MainWindow, "_on_swap", record)
    rc = main(["--front", files["af"], "--lateral", files["al"], "--b-front", files["bf"], "--b-lateral", files["bl"],
               "--swap", "lateral", "--screenshot", str(tmp_path / "swap.png"), "--size", "1200x800"])
    assert rc == 0 and (tmp_path / "swap.png").exists()
    assert len(shown) == 1 and shown[0][0], "the swap was not shown before the screenshot"
    bodies = shown[0][1]
    assert set(bodies) == {"A", "B", "A front + B lateral", "B front + A lateral"}
    assert not np.allclose(bodies["A"], bodies["A front + B lateral"], atol=1e-4)

    # subject B has nothing drawn: the screenshot is written, the swap's error goes to stderr, rc 1
    capsys.readouterr()
    rc = main(["--front", files["af"], "--lateral", files["al"], "--swap", "front",
               "--screenshot", str(tmp_path / "no_b.png"), "--size", "1200x800"])
    assert rc == 1 and (tmp_path / "no_b.png").exists() and len(shown) == 1
    assert "subject B has no front mask" in capsys.readouterr().err
    _event_loops_run()



def test_quitting_while_the_other_layouts_weights_load_exits_cleanly(tmp_path):
    """The app quit just after its networks were ready, while the paper layout's weights still loaded on a
    thread of their own: the process ended with std::terminate (exit code 134, "terminate called without an
    active exception"), the thread being a daemon still inside torch. Now closing waits for it."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(f"""
        import sys, time
        from PySide6.QtWidgets import QApplication
        app = QApplication(sys.argv[:1])
        import torch
        from shapemask_studio.app.main_window import MainWindow
        from shapemask_studio.core.inference import Predictor
        load = Predictor.for_layout

        def slow_load(self, layout):  # (a slower machine: torch builds modules for seconds)
            t0 = time.time()
            while time.time() - t0 < 4:
                torch.nn.Linear(512, 512)
            return load(self, layout)

        Predictor.for_layout = slow_load
        w = MainWindow(autosave_dir={str(tmp_path)!r}, recovery="discard")
        w.confirm_close_unsaved = False
        w.show()
        t0 = time.time()
        while not (w.model_ready or w.model_error) and time.time() - t0 < 120:
            app.processEvents()
            time.sleep(0.005)
        import threading
        loading = [t.name for t in threading.enumerate() if t.name == "shapemask-layouts"]
        w.close()
        print("ready", w.model_ready, "loading", loading)
    """)
    for _ in range(2):
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stdout + proc.stderr[-2000:]
        assert "ready True" in proc.stdout, proc.stdout + proc.stderr[-2000:]


def test_without_a_display_the_app_says_so(monkeypatch, capsys):
    """On a machine with no display the app said, through Qt, that a library was missing (and aborted): it now
    says that there is no display and how to draw it off screen, and exits with 2."""
    from shapemask_studio.app.__main__ import main

    for var in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    assert main([]) == 2
    err = capsys.readouterr().err
    assert "no display" in err and "xvfb-run" in err


# ------------------------------------------------- what the panels and caption show
def test_the_captions_fit_score_is_the_shown_bodys(qtbot, window, predictor):
    """The score came from the body's extras while the new body's were still on their way, and stayed there."""
    draw_body(qtbot, window, predictor)
    first = window.subject.extras.prediction.iou
    doc = window.document("front")
    doc.set_mask(ndimage.binary_dilation(doc.snapshot(), iterations=8))  # a fatter body, which fits another way
    wait_settled(qtbot, window)
    subj = window.subject
    assert subj.extras_id == subj.shown_id and subj.extras.prediction.iou != first
    score = " ".join(f"{k[0].upper()} {v:.2f}" for k, v in subj.extras.prediction.iou.items())
    assert window.body_view.caption.text().endswith("IoU " + score), window.body_view.caption.text()


def test_a_subject_without_measurements_shows_none_of_the_others(qtbot, window, predictor, monkeypatch):
    from shapemask_studio.app import workers

    draw_body(qtbot, window, predictor)
    assert window.measurements.values, "A is measured"

    def broken(*args, **kwargs):
        raise RuntimeError("overlay bug")

    monkeypatch.setattr(workers, "_extras", broken)
    window.subjects_panel.select("B")
    front, lateral = body_masks(predictor, seed=11)
    window.document("front").set_mask(front)
    window.document("lateral").set_mask(lateral)
    wait_settled(qtbot, window)
    assert window.subject.shown is not None and window.subject.extras is None
    window.subjects_panel.select("A")
    assert window.measurements.values
    window.subjects_panel.select("B")
    assert not window.measurements.values and "Not measured" in window.measurements.note.text()


def test_a_swap_shown_ends_with_a_change_of_net_and_keep_says_what_it_exchanges(qtbot, window, predictor):
    buttons = (window.subjects_panel.swap_lateral, window.subjects_panel.swap_front)
    for name, seed in (("A", None), ("B", 11)):
        qtbot.wait(1)
        assert not any(b.isEnabled() for b in buttons), "a swap needs both views of both subjects"
        front, lateral = body_masks(predictor, seed=seed)
        window.document("front", name).set_mask(front)
        window.document("lateral", name).set_mask(lateral)
    wait_settled(qtbot, window)
    assert all(b.isEnabled() for b in buttons)
    window.swap("front")
    qtbot.waitUntil(lambda: window.subjects_panel.keep.isEnabled(), timeout=SETTLE_TIMEOUT_MS)
    assert "frontal" in window.subjects_panel.keep.text()
    labels = [label for label, _ in window.body_view._compare_bodies]
    assert labels[2].endswith("(new A)") and labels[2].startswith("B front"), labels  # A keeps its lateral
    window.set_net("frontal")
    assert not window.body_view.comparing and not window.subjects_panel.keep.isEnabled()
    assert window.subjects_panel.keep.text() == "Keep the swap"
    # a swap still on its way when the net changes is dropped, not shown as if the frontal net had made it
    window.swap("lateral")
    window.set_net("joint")
    qtbot.waitUntil(lambda: "swap" not in window._jobs.values(), timeout=SETTLE_TIMEOUT_MS)
    qtbot.wait(50)
    assert not window.body_view.comparing and not window.subjects_panel.keep.isEnabled()


def test_undo_and_redo_are_enabled_where_there_is_a_step(qtbot, window, predictor):
    act = window.act

    def enabled():
        qtbot.wait(1)  # (they follow the history from the event loop)
        return act["undo"].isEnabled(), act["redo"].isEnabled()

    assert enabled() == (False, False)
    drag(window.canvases["front"], [(60, 40), (200, 40)])
    assert enabled() == (True, False)
    window.undo()
    assert enabled() == (False, True)
    window.subjects_panel.select("B")
    assert enabled() == (False, False), "B has no steps"
    start_from_mean(qtbot, window)  # one step of both views
    assert enabled() == (True, False)
    window.undo()
    assert enabled() == (False, True)
    window.subjects_panel.select("A")
    assert enabled() == (False, True)


def test_a_letter_typed_in_a_combo_box_is_the_boxs(qtbot, window):
    """O chose "off" in the heatmap box, and also toggled the overlap (a one-key shortcut); M in the Scan panel's
    Unit box toggled the mirror."""
    overlap, mirror = window.act["overlap"].isChecked(), window.act["mirror"].isChecked()
    window.heatmap_combo.setFocus()
    qtbot.keyClick(window.heatmap_combo, Qt.Key.Key_O, Qt.KeyboardModifier.NoModifier)
    assert window.act["overlap"].isChecked() == overlap
    assert window.heatmap_combo.currentText() == "off"
    unit = window.scan_panel.frame_boxes["unit"]
    qtbot.keyClick(unit, Qt.Key.Key_M, Qt.KeyboardModifier.NoModifier)
    assert window.act["mirror"].isChecked() == mirror and unit.currentText() == "m"


def test_reload_networks_brings_back_a_body_space_that_failed_to_load(qtbot, make_window, predictor):
    """The start-up message says to restore the files and use Reload networks: the networks came back, the body
    space (and so any body drawn) did not; and a second box stacked on the first."""
    state = {"space": False, "model": False}

    def space_loader():
        if not state["space"]:
            raise ShapeMaskError("body space not found: body_space.npz")
        return predictor.space

    def predictor_loader():
        if not state["model"]:
            raise ShapeMaskError("trained for another body space")
        return predictor

    w = make_window(space_loader=space_loader, predictor_loader=predictor_loader)
    qtbot.waitUntil(lambda: bool(w.model_error), timeout=SETTLE_TIMEOUT_MS)
    assert w.space is None and w.space_error and len(w._boxes) == 1, [b.text() for b in w._boxes]
    assert "Reload networks" in w._boxes[0].text()
    state.update(space=True, model=True)
    w.reload_networks()
    qtbot.waitUntil(lambda: w.model_ready and w.space is not None, timeout=SETTLE_TIMEOUT_MS)
    assert w.statusBar().currentMessage() == "Networks loaded"
    draw_body(qtbot, w, predictor)
    assert w.subject.shown is not None


def test_a_change_of_the_settings_a_session_holds_is_unsaved_and_autosaved(qtbot, window, predictor, tmp_path):
    """The stature, net and side layout are in the session file: changed alone after a save, closing removed the
    autosave and lost them. And a suffix typed in capitals is the suffix."""
    draw_body(qtbot, window, predictor)
    job = window.save_session(str(tmp_path / "Body.SMSESSION"))
    qtbot.waitUntil(lambda: job not in window._jobs, timeout=SETTLE_TIMEOUT_MS)
    assert (tmp_path / "Body.SMSESSION").exists() and not window._unsaved()
    window.export_panel.height_cm.setValue(190.0)
    assert window._unsaved() and window._autosave_dirty
    window.export_panel.height_cm.setValue(170.0)
    assert not window._unsaved()
    window.set_net("frontal")
    assert window._unsaved()


def test_opening_a_session_stops_a_scan_import_under_way(qtbot, window, predictor, tmp_path):
    """The import went on and its masks replaced the session's just opened."""
    from shapemask_studio.app.document import resample_mask
    from shapemask_studio.core.export import to_canonical, to_obj
    from shapemask_studio.core.session import SessionState, SubjectState

    space = predictor.space
    path = tmp_path / "scan.obj"
    path.write_text(to_obj(to_canonical(space.to_vertices(space.sample(1, np.random.default_rng(2))[0]), 175.0),
                           space.faces))
    front, lateral = body_masks(predictor, seed=9)
    window.import_scan(str(path))
    assert window._scan_job is not None
    window.apply_session(SessionState(subjects={"A": SubjectState(front, lateral, "A")}, active="A", settings={}))
    assert window._scan_job is None
    wait_settled(qtbot, window)
    qtbot.wait(200)
    assert window.scan is None and np.array_equal(window.document("front").mask, resample_mask(front, window.doc_shape))


def test_save_writes_to_the_session_file_opened_or_saved_last_and_the_title_says_which(qtbot, window, predictor,
                                                                                        tmp_path, monkeypatch):
    asked = []
    monkeypatch.setattr(window, "_ask_save", lambda *a, **k: asked.append(a) or str(tmp_path / "first.smsession"))
    assert window.windowTitle().startswith("untitled")
    draw_body(qtbot, window, predictor)
    qtbot.wait(1)
    assert window.isWindowModified()
    job = window.save_session()  # the first time: asks
    qtbot.waitUntil(lambda: job not in window._jobs, timeout=SETTLE_TIMEOUT_MS)
    assert len(asked) == 1 and window.windowTitle().startswith("first.smsession") and not window.isWindowModified()
    drag(window.canvases["front"], [(60, 40), (200, 40)])
    qtbot.wait(1)
    assert window.isWindowModified()
    job = window.save_session()  # then: to that file, without asking
    qtbot.waitUntil(lambda: job not in window._jobs, timeout=SETTLE_TIMEOUT_MS)
    assert len(asked) == 1 and not window.isWindowModified()
    window.save_session(ask=True)  # Save as: asks
    assert len(asked) == 2


def test_a_sessions_reference_from_another_body_space_is_not_restored_as_another_body(qtbot, window, predictor):
    """A session records no body space: its reference coefficients, opened beside other weights' body space,
    were silently another body."""
    from shapemask_studio.core.session import load_session, save_session

    draw_body(qtbot, window, predictor)
    window.pin_reference()
    state = load_session(save_session(window.session_state()))
    assert state.settings["body_space"] == window.space_info.fingerprint and len(state.settings["body_space"]) == 16
    window._clear_reference()
    window.apply_session(state)
    assert window.reference_coeffs is not None, "the same body space: restored"
    state.settings["body_space"] = "0123456789abcdef"
    window.apply_session(state)
    assert window.reference_coeffs is None and "another body space" in window.statusBar().currentMessage()


# ------------------------------------------------- sessions: what replaces a drawing
def _answer(monkeypatch, button, asked=None):
    """QMessageBox.question answers ``button`` (and records the question's text in ``asked``)."""
    from PySide6.QtWidgets import QMessageBox

    monkeypatch.setattr(QMessageBox, "question", lambda *a, **k: (
        asked.append(a[2]) if asked is not None else None, getattr(QMessageBox.StandardButton, button))[1])


def test_opening_a_session_over_an_unsaved_drawing_asks_first(qtbot, window, predictor, tmp_path, monkeypatch):
    """File > Open replaced a drawing no file held without a word (the status bar said it was one Undo away;
    closing then lost it). Cancel keeps it; Save writes it, then opens; Discard opens."""
    from PySide6.QtWidgets import QFileDialog

    from shapemask_studio.core.session import SessionState, SubjectState, load_session, save_session

    theirs_front, theirs_lateral = body_masks(predictor, seed=11)
    other = tmp_path / "other.smsession"
    other.write_bytes(save_session(SessionState(subjects={"A": SubjectState(theirs_front, theirs_lateral, "A")})))
    monkeypatch.setattr(QFileDialog, "getOpenFileName", lambda *a, **k: (str(other), ""))
    mine, _ = body_masks(predictor, seed=12)
    window.document("front").set_mask(mine)
    asked = []
    _answer(monkeypatch, "Cancel", asked)
    window.act["open"].trigger()
    wait_settled(qtbot, window)
    assert asked and "no session file holds" in asked[0]
    assert np.array_equal(window.document("front").mask, mine), "Cancel keeps the drawing"

    kept = tmp_path / "mine.smsession"
    monkeypatch.setattr(window, "_ask_save", lambda *a, **k: str(kept))
    _answer(monkeypatch, "Save")
    window.act["open"].trigger()
    qtbot.waitUntil(lambda: np.array_equal(window.document("front").mask, theirs_front), timeout=SETTLE_TIMEOUT_MS)
    assert np.array_equal(load_session(kept.read_bytes()).subjects["A"].front, mine), "saved, then opened"
    assert window.session_path == str(other)

    window.document("front").set_mask(mine)
    _answer(monkeypatch, "Discard")
    window._on_files_dropped("front", [str(other)])  # (a dropped session file asks too)
    qtbot.waitUntil(lambda: np.array_equal(window.document("front").mask, theirs_front), timeout=SETTLE_TIMEOUT_MS)
    _answer(monkeypatch, "Cancel", asked := [])
    window.act["open"].trigger()  # the drawing is the file's as it is: nothing to ask
    wait_settled(qtbot, window)
    assert not asked


def test_a_new_session_asks_then_starts_empty_and_untitled(qtbot, window, predictor, tmp_path, monkeypatch):
    """There was no File > New: Clear left the last file's name, and Ctrl+S wrote the new drawing over it."""
    draw_body(qtbot, window, predictor)
    window.document("lateral", "B").set_mask(body_masks(predictor, seed=3)[1])
    job = window.save_session(str(tmp_path / "first.smsession"))
    qtbot.waitUntil(lambda: job not in window._jobs, timeout=SETTLE_TIMEOUT_MS)
    drag(window.canvases["front"], [(60, 40), (200, 40)])
    drawn = window.document("front").snapshot()
    asked = []
    _answer(monkeypatch, "Cancel", asked)
    window.act["new"].trigger()
    assert asked and "changes not saved to first.smsession" in asked[0]
    assert np.array_equal(window.document("front").mask, drawn)
    _answer(monkeypatch, "Discard")
    window.act["new"].trigger()
    assert all(d.is_empty for d in window._all_docs())
    assert window.session_path is None and window.windowTitle().startswith("untitled")
    asked_name = []
    monkeypatch.setattr(window, "_ask_save", lambda *a, **k: asked_name.append(a) or None)
    window.document("front").set_mask(drawn)
    window.save_session()
    assert asked_name, "Save asks for a name: the new drawing does not go over first.smsession"
    window.undo()  # (Ctrl+Z: the masks set after New)
    window.undo()  # the drawing New replaced
    assert np.array_equal(window.document("front").mask, drawn)
    wait_settled(qtbot, window)


def test_undo_back_to_the_saved_masks_is_not_unsaved(qtbot, window, predictor, tmp_path):
    """The unsaved mark compared mask versions, which undo and redo raise too."""
    draw_body(qtbot, window, predictor)
    job = window.save_session(str(tmp_path / "s.smsession"))
    qtbot.waitUntil(lambda: job not in window._jobs, timeout=SETTLE_TIMEOUT_MS)
    assert not window._unsaved()
    drag(window.canvases["front"], [(60, 40), (200, 40)])
    assert window._unsaved()
    window.undo()
    assert not window._unsaved()
    qtbot.wait(1)
    wait_settled(qtbot, window)


def test_a_session_read_with_less_than_it_holds_is_not_saved_over(qtbot, window, predictor, tmp_path, monkeypatch):
    """A file of three subjects at 512 px, opened here (two subjects, 256 px masks), then Ctrl+S: it was
    rewritten with two subjects at 256 px."""
    from shapemask_studio.core.session import SessionState, SubjectState, load_session, save_session

    f, lat = body_masks(predictor, seed=2, shape=(512, 512))
    path = tmp_path / "big.smsession"
    path.write_bytes(save_session(SessionState(subjects={n: SubjectState(f, lat, n) for n in "ABC"})))
    messages = []
    window.statusBar().messageChanged.connect(messages.append)
    window.open_session(str(path))
    qtbot.waitUntil(lambda: not window.document("front").is_empty, timeout=SETTLE_TIMEOUT_MS)
    assert any("subjects C left out" in m and "512x512 px masks resampled" in m and "new name" in m
               for m in messages), messages
    assert window.session_path is None and window._unsaved()
    asked = []
    monkeypatch.setattr(window, "_ask_save", lambda *a, **k: asked.append(a) or None)
    window.save_session()
    assert asked
    assert set(load_session(path.read_bytes()).subjects) == {"A", "B", "C"}
    wait_settled(qtbot, window)


def test_a_recovered_drawing_keeps_its_session_file(qtbot, make_window, predictor, autosave_dir, tmp_path):
    """Saved to proj.smsession, changed, closed (autosaved, not asked): restored, it was "untitled" and forgot
    the file it was of."""
    w = make_window()
    front, lateral = body_masks(predictor, seed=8)
    w.document("front").set_mask(front)
    proj = tmp_path / "proj.smsession"
    job = w.save_session(str(proj))
    qtbot.waitUntil(lambda: job not in w._jobs, timeout=SETTLE_TIMEOUT_MS)
    w.document("lateral").set_mask(lateral)
    w.close()
    again = make_window(recovery="restore")
    assert again.session_path == str(proj)
    assert again.windowTitle().startswith("proj.smsession") and again.isWindowModified()
    assert "not saved to proj.smsession" in again.statusBar().currentMessage()
    assert np.array_equal(again.document("lateral").mask, lateral)


def test_a_reference_restored_before_the_body_space_loads_is_checked_once_it_has(qtbot, make_window, predictor,
                                                                                 autosave_dir):
    """The autosave is restored while the window is built, before the body space loads: its reference of
    another body space was shown as a body of this one (and the next save stamped it with this one's)."""
    import threading

    from shapemask_studio.core.session import SessionState, SubjectState, save_session

    front, lateral = body_masks(predictor, seed=5)
    autosave_dir.mkdir(parents=True, exist_ok=True)
    for made_in, coeffs, restored in (("0123456789abcdef", np.full(50, 0.5), False), (None, np.full(3, 0.5), False),
                                      (None, np.full(50, 1e4), False), (None, np.full(50, 0.1), True)):
        settings = {"body_space": made_in} if made_in else {}
        (autosave_dir / "autosave.smsession").write_bytes(save_session(SessionState(
            subjects={"A": SubjectState(front, lateral, "A")}, settings=settings,
            reference_coeffs=coeffs.astype(np.float32))))
        loads = threading.Event()
        w = make_window(recovery="restore", space_loader=lambda: (loads.wait(20), predictor.space)[1])
        assert w.space_info is None and w.reference_coeffs is not None, "restored before the body space loaded"
        loads.set()
        qtbot.waitUntil(lambda: w.space_info is not None, timeout=SETTLE_TIMEOUT_MS)
        assert (w.reference_coeffs is not None) is restored, (made_in, coeffs[:2])
        if not restored:
            assert "not restored" in w.statusBar().currentMessage()
        wait_settled(qtbot, w)
        w.close()


def test_a_session_keeps_the_export_frame_and_the_current_view_and_says_it_keeps_no_scan(
        qtbot, make_window, window, predictor, tmp_path):
    _import_mean_body_scan(qtbot, window, predictor, tmp_path)
    window.export_panel.y_up.setChecked(True)
    window._set_current_view("lateral")
    path = tmp_path / "s.smsession"
    window.save_session(str(path))
    qtbot.waitUntil(lambda: "Session saved" in window.statusBar().currentMessage(), timeout=SETTLE_TIMEOUT_MS)
    assert "without the scan scan.obj" in window.statusBar().currentMessage()
    other = make_window()
    messages = []
    other.statusBar().messageChanged.connect(messages.append)
    other.open_session(str(path))
    qtbot.waitUntil(lambda: any(m.startswith("Opened") for m in messages), timeout=SETTLE_TIMEOUT_MS)
    assert any("saved with the scan scan.obj loaded" in m for m in messages), messages
    assert other.export_panel.y_up.isChecked() and other.current_view == "lateral"
    wait_settled(qtbot, other)


def test_a_session_file_too_large_is_named_so(qtbot, window, tmp_path):
    """Read in part, a file past the limit was "not a zip archive, or it is truncated"."""
    from shapemask_studio.core.session import MAX_SESSION_BYTES

    path = tmp_path / "huge.smsession"
    with open(path, "wb") as fh:
        fh.truncate(MAX_SESSION_BYTES + 1)  # (sparse)
    window.open_session(str(path))
    qtbot.waitUntil(lambda: bool(window.errors), timeout=SETTLE_TIMEOUT_MS)
    assert "huge.smsession" in window.errors[-1] and "too large" in window.errors[-1], window.errors


def test_a_second_scan_is_its_subjects_and_the_panels_settings_stay_with_the_first(qtbot, window, predictor,
                                                                                   tmp_path):
    """A scan into A (metres), then another into B (cm, a smaller person): A's body was fitted onto B's scan and
    exported in its frame and units, and the facing set in the Scan panel for A's file was read into B's."""
    from shapemask_studio.app.document import resample_mask
    from shapemask_studio.core.export import to_canonical, to_obj
    from shapemask_studio.core.masks import frame_mask
    from shapemask_studio.core.scan_import import load_scan, scan_masks

    space = predictor.space
    first, second = tmp_path / "a.obj", tmp_path / "b.obj"
    first.write_text(to_obj(to_canonical(space.mean, 180.0), space.faces))
    v = space.to_vertices(space.sample(1, np.random.default_rng(4))[0])
    second.write_text(to_obj(to_canonical(v, 120.0) * 100.0, space.faces))  # cm
    window.import_scan(str(first))
    qtbot.waitUntil(lambda: window.scan is not None or bool(window.errors), timeout=SETTLE_TIMEOUT_MS)
    wait_settled(qtbot, window)
    a_scan = window.scan
    window.scan_panel.frame_boxes["facing"].setCurrentText("-y")  # (right for it: imported again with it)
    qtbot.waitUntil(lambda: window.scan is not a_scan or bool(window.errors), timeout=SETTLE_TIMEOUT_MS)
    wait_settled(qtbot, window)
    window.subjects_panel.select("B")
    window.import_scan(str(second))
    assert window.scan_panel.frame() == {"unit": None, "up": None, "facing": None}
    assert "facing -y were for a.obj: back to auto" in window.statusBar().currentMessage()
    qtbot.waitUntil(lambda: window.scan_owner == "B" or bool(window.errors), timeout=SETTLE_TIMEOUT_MS)
    wait_settled(qtbot, window)
    assert window.subjects["B"].shown.frame == "scan" and window.subjects["A"].shown.frame == "normalized"
    window.set_heatmap_mode("scan")
    window.subjects_panel.select("A")
    wait_settled(qtbot, window)
    assert window.heatmap_values(window.subjects["A"]) is None  # (A's body is measured against no scan)
    assert "another subject's" in window.statusBar().currentMessage()
    # the scan's masks at the canvas's size, as a mask image's (framed at 128 px and resampled, they were coarser)
    sm = scan_masks(load_scan(str(second), predictor=predictor), predictor)
    expected = resample_mask(frame_mask(sm.front_clean, out_px=window.doc_shape[0]), window.doc_shape)
    coarse = resample_mask(sm.front, window.doc_shape)
    assert np.array_equal(window.document("front", "B").mask, expected)
    assert not np.array_equal(expected, coarse)


def test_a_body_far_from_its_scan_in_places_is_warned_about_once(qtbot, window, predictor, tmp_path):
    """A scan cut off at the feet is as tall as what is left of it: the body took that height and the
    measurements with it, with no word (the CLI warned; the app did not)."""
    from shapemask_studio.core.export import to_canonical, to_obj

    space = predictor.space
    v = to_canonical(space.to_vertices(space.sample(1, np.random.default_rng(2))[0]), 175.0)
    f = space.faces[(v[space.faces][:, :, 2] > 0.25).all(axis=1)]  # the feet and shins cut off
    path = tmp_path / "no_feet.obj"
    path.write_text(to_obj(v, f))
    window.import_scan(str(path))
    qtbot.waitUntil(lambda: bool(window.scan is not None or window.errors), timeout=SETTLE_TIMEOUT_MS)
    wait_settled(qtbot, window)
    assert window.scan is not None
    far = [e for e in window.errors if "lies far from the scan" in e]
    assert len(far) == 1 and "Stature" in far[0], window.errors
    assert window.scan_panel.repairs.item(0).text().startswith("warning: the fitted body lies far")
    drag(window.canvases["front"], [(60, 40), (200, 40)])  # (the user's edits are not warned about again)
    wait_settled(qtbot, window)
    assert len([e for e in window.errors if "lies far from the scan" in e]) == 1


def test_a_drawing_restored_with_less_is_untitled_and_the_autosave_follows_a_save_as(qtbot, make_window, predictor,
                                                                                      autosave_dir, tmp_path):
    """An autosave restored with less than it holds (a subject this app has not) stayed the drawing of its
    session file: Ctrl+S wrote that file over with less. And after Save as, the autosave still named the file
    before: a crash then restored the drawing as that one's."""
    from shapemask_studio.core.session import SessionState, SubjectState, load_session, save_session

    front, lateral = body_masks(predictor, seed=8)
    proj = tmp_path / "proj.smsession"
    state = SessionState(subjects={n: SubjectState(front, lateral, n) for n in "ABC"},
                         settings={"session_path": str(proj)})
    proj.write_bytes(save_session(state))
    autosave_dir.mkdir(parents=True, exist_ok=True)
    (autosave_dir / "autosave.smsession").write_bytes(save_session(state))
    w = make_window(recovery="restore")
    assert np.array_equal(w.document("front").mask, front)
    assert w.session_path is None, "restored without subject C: not proj.smsession's drawing"
    wait_settled(qtbot, w)
    first, second = tmp_path / "first.smsession", tmp_path / "second.smsession"
    for path in (first, second):
        job = w.save_session(str(path))
        qtbot.waitUntil(lambda: job not in w._jobs, timeout=SETTLE_TIMEOUT_MS)
    assert w._autosave_dirty
    w.autosave_now(sync=True)
    assert load_session((autosave_dir / "autosave.smsession").read_bytes()).settings["session_path"] == str(second)


def test_a_scan_imported_again_that_changes_only_the_stature_is_unsaved_and_autosaved(qtbot, window, predictor,
                                                                                       tmp_path):
    """The scan's masks come back the same (they are framed): its stature, set anew, was in the file's
    saved_state but marked nothing (no title mark, no autosave)."""
    _import_mean_body_scan(qtbot, window, predictor, tmp_path)
    window.export_panel.height_cm.setValue(150.0)
    job = window.save_session(str(tmp_path / "s.smsession"))
    qtbot.waitUntil(lambda: job not in window._jobs, timeout=SETTLE_TIMEOUT_MS)
    window._autosave_dirty = False
    assert not window._unsaved()
    window.import_scan(str(tmp_path / "scan.obj"))
    qtbot.waitUntil(lambda: window._scan_job is None, timeout=SETTLE_TIMEOUT_MS)
    wait_settled(qtbot, window)
    assert window.height_cm == pytest.approx(175.0, abs=0.2) and window._unsaved()
    qtbot.waitUntil(window.isWindowModified, timeout=SETTLE_TIMEOUT_MS)  # (the title's mark)
    from shapemask_studio.core.session import load_session

    def autosaved() -> bool:
        path = window.autosave_path
        return path.exists() and load_session(path.read_bytes()).settings.get("statures", {}).get("A") == 175.0

    qtbot.waitUntil(autosaved, timeout=SETTLE_TIMEOUT_MS)
