"""The mask canvas draws the prediction's outline and joints, and keeps them through partial repaints."""

from __future__ import annotations

import numpy as np
from PySide6.QtGui import QColor

from shapemask_studio.app.canvas import JOINT_RGB, OUTLINE_RGB, POOR_FIT_RGB, MaskCanvas
from shapemask_studio.app.document import MaskDocument
from shapemask_studio.app.overlays import ViewOverlay


def _count(canvas, rgb: str, tol: int = 40) -> int:
    img = canvas.grab().toImage()
    w, h = img.width(), img.height()
    ptr = img.convertToFormat(img.Format.Format_RGB32).constBits()
    a = np.frombuffer(ptr, np.uint8).reshape(h, w, 4)[..., :3].astype(int)  # BGRA
    c = QColor(rgb)
    return int((np.abs(a - np.array([c.blue(), c.green(), c.red()])).max(axis=2) < tol).sum())


def _canvas(qtbot):
    c = MaskCanvas("front")
    qtbot.addWidget(c)
    c.resize(300, 320)
    doc = MaskDocument((64, 64), "front")
    c.set_document(doc)
    c.show()
    qtbot.waitExposed(c)
    square = np.array([[10, 10], [50, 10], [50, 50], [10, 50]], np.float32)  # document (x, y)
    c.set_bones(np.array([[0, 1]]))
    c.set_overlay(ViewOverlay(outline=[square], joints=np.array([[20, 20], [40, 40]], np.float32)))
    return c, doc


def test_outline_and_joints_are_drawn_and_follow_the_toggles(qtbot):
    c, _ = _canvas(qtbot)
    assert _count(c, OUTLINE_RGB) > 100 and _count(c, JOINT_RGB) > 10
    c.set_toggles(outline=False)
    assert _count(c, OUTLINE_RGB) == 0 and _count(c, JOINT_RGB) > 10
    c.set_toggles(joints=False)
    assert _count(c, JOINT_RGB) == 0
    c.set_toggles(outline=True, joints=True)
    c.set_overlay(None)
    assert _count(c, OUTLINE_RGB) == 0


def test_a_dab_repaints_its_region_and_the_outline_stays(qtbot):
    c, doc = _canvas(qtbot)
    before = _count(c, OUTLINE_RGB)
    doc.begin_stroke()
    doc.stroke_to(30, 30)  # inside the square: a partial repaint
    doc.commit_stroke()
    qtbot.wait(20)
    assert doc.mask[30, 30]
    assert abs(_count(c, OUTLINE_RGB) - before) < 0.05 * before
    c.resize(400, 420)  # a new size: the layer is redrawn at the new scale
    qtbot.wait(20)
    assert _count(c, OUTLINE_RGB) > before


def test_a_low_iou_is_marked_as_a_poor_match(qtbot):
    c, _ = _canvas(qtbot)
    square = np.array([[10, 10], [50, 10], [50, 50], [10, 50]], np.float32)
    c.set_overlay(ViewOverlay(outline=[square], iou=0.95))
    assert _count(c, POOR_FIT_RGB, tol=30) == 0
    c.set_overlay(ViewOverlay(outline=[square], iou=0.41))
    assert _count(c, POOR_FIT_RGB, tol=30) > 20


def test_a_second_figure_in_the_drawing_is_pointed_out(qtbot):
    c, _ = _canvas(qtbot)
    square = np.array([[10, 10], [50, 10], [50, 50], [10, 50]], np.float32)
    c.set_overlay(ViewOverlay(outline=[square], iou=0.95, figures=2))
    assert "2 separate figures" in c.warning_text and "poor match" not in c.warning_text
    assert _count(c, POOR_FIT_RGB, tol=30) > 20
    c.set_overlay(ViewOverlay(outline=[square], iou=0.95))
    assert c.warning_text == ""
