"""Side panels: measurements, subjects A/B and swaps, scan import, export, refinement.

Each panel only shows state and emits a signal per user action; the main
window does the work (through the worker).
"""

from __future__ import annotations

from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import (
    QButtonGroup,
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QFormLayout,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QListWidget,
    QProgressBar,
    QPushButton,
    QRadioButton,
    QSizePolicy,
    QTableWidget,
    QTableWidgetItem,
    QVBoxLayout,
    QWidget,
    QHeaderView,
)

from shapemask_studio.core.export import DEFAULT_HEIGHT_CM, MAX_HEIGHT_CM, MIN_HEIGHT_CM


class MeasurementsPanel(QGroupBox):
    """Body measurements in cm, updated with each body."""

    def __init__(self, parent: QWidget | None = None):
        super().__init__("Measurements (cm)", parent)
        self.table = QTableWidget(0, 2, self)
        self.table.setHorizontalHeaderLabels(["", "cm"])
        self.table.verticalHeader().setVisible(False)
        self.table.horizontalHeader().setSectionResizeMode(0, QHeaderView.ResizeMode.Stretch)
        self.table.horizontalHeader().setSectionResizeMode(1, QHeaderView.ResizeMode.ResizeToContents)
        self.table.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        self.table.setSelectionMode(QTableWidget.SelectionMode.NoSelection)
        self.table.setMinimumHeight(200)
        self.note = QLabel("", self)
        self.note.setWordWrap(True)
        self.note.setStyleSheet("color: #8b949e;")
        lay = QVBoxLayout(self)
        lay.addWidget(self.table)
        lay.addWidget(self.note)
        self.values: dict[str, float] = {}
        self._definitions: dict[str, str] = {}
        try:
            from shapemask_studio.core.measure import DEFINITIONS

            self._definitions = dict(DEFINITIONS)
        except ImportError:
            pass

    def set_measurements(self, values: dict | None, note: str = "") -> None:
        self.values = dict(values or {})
        self.note.setText(note)
        names = list(self.values)
        if self.table.rowCount() != len(names):
            self.table.setRowCount(len(names))
        for row, name in enumerate(names):
            item = self.table.item(row, 0)
            if item is None:
                item = QTableWidgetItem()
                self.table.setItem(row, 0, item)
            item.setText(name.replace("_", " "))
            item.setToolTip(self._definitions.get(name, ""))
            val = self.table.item(row, 1)
            if val is None:
                val = QTableWidgetItem()
                val.setTextAlignment(Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter)
                self.table.setItem(row, 1, val)
            v = self.values[name]
            val.setText(f"{v:.1f}" if isinstance(v, (int, float)) else str(v))


KEEP_SWAP_TEXT = "Keep the swap"


class SubjectsPanel(QGroupBox):
    """Subjects A and B; swapping their masks."""

    subject_selected = Signal(str)
    swap_requested = Signal(str)  # "lateral" or "front"
    comparison_closed = Signal()
    swap_kept = Signal()

    def __init__(self, names=("A", "B"), parent: QWidget | None = None):
        super().__init__("Subjects", parent)
        self.group = QButtonGroup(self)
        row = QHBoxLayout()
        self.buttons: dict[str, QRadioButton] = {}
        for name in names:
            b = QRadioButton(f"Subject {name}", self)
            self.group.addButton(b)
            self.buttons[name] = b
            b.toggled.connect(lambda on, n=name: on and self.subject_selected.emit(n))
            row.addWidget(b)
        self.buttons[names[0]].setChecked(True)
        # Both swaps build the same two bodies (A's front with B's lateral, B's front with A's lateral); they
        # differ in which masks "Keep" exchanges, and so in which subject each body becomes.
        self.swap_lateral = QPushButton("Swap lateral masks", self)
        self.swap_lateral.setToolTip("Show A and B beside A with B's lateral mask and B with A's lateral mask; "
                                     "Keep then exchanges the lateral masks (A and B need both views drawn)")
        self.swap_front = QPushButton("Swap frontal masks", self)
        self.swap_front.setToolTip("Show A and B beside A with B's frontal mask and B with A's frontal mask; "
                                   "Keep then exchanges the frontal masks (A and B need both views drawn)")
        self.back = QPushButton("Back to one body", self)
        self.back.setEnabled(False)
        self.keep = QPushButton(KEEP_SWAP_TEXT, self)
        self.keep.setToolTip("Exchange the swapped masks between A and B for good: each subject becomes the body "
                             "labelled \"new\" (Ctrl+Z undoes it, in subject A and in subject B)")
        self.keep.setEnabled(False)
        self.keep.clicked.connect(self.swap_kept.emit)
        self.swap_lateral.clicked.connect(lambda: self.swap_requested.emit("lateral"))
        self.swap_front.clicked.connect(lambda: self.swap_requested.emit("front"))
        self.back.clicked.connect(self.comparison_closed.emit)
        lay = QVBoxLayout(self)
        lay.addLayout(row)
        grid = QGridLayout()
        grid.addWidget(self.swap_lateral, 0, 0)
        grid.addWidget(self.swap_front, 0, 1)
        grid.addWidget(self.back, 1, 0)
        grid.addWidget(self.keep, 1, 1)
        lay.addLayout(grid)

    def select(self, name: str) -> None:
        b = self.buttons.get(name)
        if b is not None and not b.isChecked():
            b.setChecked(True)


#: the scan frame's choices (``auto``: detected), as ``load_scan`` takes them
SCAN_UNITS = ("auto", "m", "cm", "mm", "in")
SCAN_UPS = ("auto", "+z", "+y", "+x", "-z", "-y", "-x")
SCAN_FACINGS = ("auto", "-y", "+y", "-x", "+x", "-z", "+z")


class ScanPanel(QGroupBox):
    """Scan import: the scan's unit, up axis and facing (detected, or set here where detection got them wrong),
    what was loaded and detected, what the mask extraction repaired."""

    import_requested = Signal()
    remove_requested = Signal()
    frame_changed = Signal()  #: the unit, up axis or facing was set: a scan loaded is imported again with it

    def __init__(self, parent: QWidget | None = None):
        super().__init__("Scan", parent)
        self.import_button = QPushButton("Import scan…", self)
        self.remove_button = QPushButton("Remove", self)
        self.remove_button.setEnabled(False)
        self.import_button.clicked.connect(self.import_requested.emit)
        self.remove_button.clicked.connect(self.remove_requested.emit)
        self.info = QLabel("Drop a mesh (OBJ, PLY, STL, …) here or import one; its masks are extracted, "
                           "repaired, and can be fixed with the brush.", self)
        self.info.setWordWrap(True)
        self.repairs = QListWidget(self)
        self.repairs.setMaximumHeight(120)
        self.repairs.setWordWrap(True)
        # (as narrow as the panel: its longest line set the side panels' width past their scroll area's)
        self.repairs.setSizePolicy(QSizePolicy.Policy.Ignored, QSizePolicy.Policy.Preferred)
        self.repairs.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.repairs.hide()
        self.frame_boxes: dict[str, QComboBox] = {}
        frame = QHBoxLayout()
        for key, label, choices in (("unit", "Unit", SCAN_UNITS), ("up", "Up", SCAN_UPS),
                                    ("facing", "Facing", SCAN_FACINGS)):
            box = QComboBox(self)
            box.addItems(choices)
            box.setToolTip(f"The scan's {label.lower()} (auto: detected); set it where the detection got it wrong")
            box.currentTextChanged.connect(lambda _t: self.frame_changed.emit())
            frame.addWidget(QLabel(label, self))
            frame.addWidget(box)
            self.frame_boxes[key] = box
        row = QHBoxLayout()
        row.addWidget(self.import_button)
        row.addWidget(self.remove_button)
        lay = QVBoxLayout(self)
        lay.addLayout(row)
        lay.addLayout(frame)
        lay.addWidget(self.info)
        lay.addWidget(self.repairs)

    def reset_frame(self) -> list[str]:
        """All three boxes back to auto, without a ``frame_changed``; returns the settings that were set."""
        was = [f"{k} {b.currentText()}" for k, b in self.frame_boxes.items() if b.currentText() != "auto"]
        for b in self.frame_boxes.values():
            b.blockSignals(True)
            b.setCurrentText("auto")
            b.blockSignals(False)
        return was

    def frame(self) -> dict:
        """The unit, up axis and facing set ({"unit": None, ...} where detected), as ``load_scan`` takes them."""
        return {k: (None if b.currentText() == "auto" else b.currentText()) for k, b in self.frame_boxes.items()}

    def show_scan(self, name: str, n_vertices: int, notices: list, repairs: dict,
                  detected: dict | None = None) -> None:
        d = detected or {}
        frame = ", ".join(f"{key} {d[key]} ({d.get(key + '_source', 'detected')})" for key in ("unit", "up", "facing")
                          if key in d)
        height = f", {d['height_m']:.2f} m tall" if isinstance(d.get("height_m"), (int, float)) else ""
        self.info.setText(f"<b>{name}</b>: {n_vertices} vertices{height}" + (f"; {frame}" if frame else "")
                          + ". Fix the masks with the brush; the heatmap shows the distance to the scan.")
        self.repairs.clear()
        for notice in notices:
            self.repairs.addItem(f"scan: {notice}")
        for view, steps in repairs.items():
            if not steps:
                self.repairs.addItem(f"{view}: no repairs needed")
            for s in steps:
                if isinstance(s, dict):
                    extra = ", ".join(f"{k} {v}" for k, v in s.items() if k not in ("step",))
                    self.repairs.addItem(f"{view}: {s.get('step', '?')} ({extra})")
                else:
                    self.repairs.addItem(f"{view}: {s}")
        self.repairs.setVisible(self.repairs.count() > 0)
        self.remove_button.setEnabled(True)

    def add_warning(self, text: str) -> None:
        """A warning on the scan loaded (its body lies far from it), first in the list of what was done."""
        self.repairs.insertItem(0, f"warning: {text}")
        self.repairs.item(0).setToolTip(text)
        self.repairs.show()

    def clear_scan(self) -> None:
        self.info.setText("No scan.")
        self.repairs.clear()
        self.repairs.hide()
        self.remove_button.setEnabled(False)


class ExportPanel(QGroupBox):
    """The shown subject's stature and the export buttons."""

    export_requested = Signal(str)  # "obj", "skeleton", "measurements", "masks"
    height_changed = Signal(float)

    def __init__(self, parent: QWidget | None = None):
        super().__init__("Export", parent)
        self.height_cm = QDoubleSpinBox(self)
        self.height_cm.setRange(MIN_HEIGHT_CM, MAX_HEIGHT_CM)
        self.height_cm.setDecimals(1)
        self.height_cm.setSingleStep(1.0)
        self.height_cm.setSuffix(" cm")
        self.height_cm.setValue(DEFAULT_HEIGHT_CM)
        self.height_cm.setKeyboardTracking(False)
        self.height_cm.setToolTip("The stature of the subject shown (each subject has its own; a scan sets its "
                                  "subject's): its measurements and exports are at it")
        self.height_cm.valueChanged.connect(self.height_changed.emit)
        self.buttons = {}
        row = QGridLayout()  # (two by two: four in a row ran past the panel's width)
        for i, (kind, text) in enumerate((("obj", "OBJ…"), ("skeleton", "Skeleton JSON…"),
                                          ("measurements", "Measurements CSV…"), ("masks", "Masks PNG…"))):
            b = QPushButton(text, self)
            b.clicked.connect(lambda _=False, k=kind: self.export_requested.emit(k))
            row.addWidget(b, i // 2, i % 2)
            self.buttons[kind] = b
        self.y_up = QCheckBox("Y up (Maya, Unity, three.js)", self)
        self.y_up.setToolTip("Write the OBJ and the skeleton with Y up and the body facing +Z; unchecked, in the "
                             "canonical frame (Z up, facing -Y: Blender with Up axis Z, Forward axis Y). A body "
                             "over a scan is written in the scan's frame either way")
        lay = QFormLayout(self)
        lay.addRow("Stature", self.height_cm)
        lay.addRow(self.y_up)
        lay.addRow(row)


class RefinePanel(QGroupBox):
    """Silhouette refinement with progress and cancel."""

    refine_requested = Signal()
    cancel_requested = Signal()

    def __init__(self, parent: QWidget | None = None):
        super().__init__("Refine", parent)
        self.refine_button = QPushButton("Refine to the silhouettes", self)
        self.refine_button.setToolTip("Adjust the body so that its silhouettes match the drawn masks better "
                                      "(both masks; where fitting made bodies less accurate in our tests, as on "
                                      "repaired outlines or under the IoU gate, the body is left as predicted, "
                                      "and the status bar says why)")
        self.cancel_button = QPushButton("Cancel", self)
        self.cancel_button.setEnabled(False)
        self.bar = QProgressBar(self)
        self.bar.setRange(0, 100)
        self.bar.setValue(0)
        self.bar.setTextVisible(True)
        self.auto = QCheckBox("Refine when I pause", self)
        self.auto.setToolTip("After a stroke, once you pause, refine the body to the drawn silhouettes "
                             "where their outline is clean enough to fit (under a second; the next stroke "
                             "cancels it)")
        self.refine_button.clicked.connect(self.refine_requested.emit)
        self.cancel_button.clicked.connect(self.cancel_requested.emit)
        row = QHBoxLayout()
        row.addWidget(self.refine_button)
        row.addWidget(self.cancel_button)
        lay = QVBoxLayout(self)
        lay.addLayout(row)
        lay.addWidget(self.auto)
        lay.addWidget(self.bar)

    def set_running(self, running: bool) -> None:
        self.refine_button.setEnabled(not running)
        self.cancel_button.setEnabled(running)
        if running:
            self.bar.setValue(0)

    def set_progress(self, fraction: float, text: str = "") -> None:
        self.bar.setValue(int(round(100 * max(0.0, min(1.0, fraction)))))
        if text:
            self.bar.setFormat(f"{text}  %p%")
