"""The window's actions, menus and toolbars, and its style sheet.

Every user command is a ``QAction`` with its shortcut and tooltip, shared by the
menus and the toolbars; the slots are :class:`MainWindow` methods.
"""

from __future__ import annotations

from PySide6.QtCore import QEvent, QObject, Qt
from PySide6.QtGui import QAction, QActionGroup, QKeySequence, QShortcut
from PySide6.QtWidgets import QAbstractSpinBox, QComboBox, QDoubleSpinBox, QLabel

from shapemask_studio.core.masks import LAYOUT_CHOICES

HEATMAPS = ("auto", "off", "silhouette", "reference", "scan")
OVERLAP_TIP = "Show the pinned reference, translucent, with the body"
#: (the bodies are drawn fitted onto a scan, in metres; the reference is in the body space's frame)
OVERLAP_SCAN_TIP = "Overlap: not while a scan is loaded (the body is drawn fitted onto the scan, the reference is not)"

STYLE_SHEET = (
    "QMainWindow, QWidget { background: #1b1d21; color: #c9d1d9; }"
    "QGroupBox { border: 1px solid #30363d; border-radius: 4px; margin-top: 14px; padding-top: 4px; }"
    "QGroupBox::title { subcontrol-origin: margin; left: 8px; color: #8b949e; }"
    "QPushButton, QToolButton, QComboBox, QDoubleSpinBox { background: #2d333b; border: 1px solid #444c56;"
    " border-radius: 3px; padding: 3px 8px; }"
    "QToolButton:checked { background: #1f6feb; }"
    # (a control that cannot act now looks it: the style above gave it the same colours)
    "QPushButton:disabled, QToolButton:disabled, QComboBox:disabled, QDoubleSpinBox:disabled { color: #545d68;"
    " background: #22272e; border-color: #373e47; }"
    "QTableWidget { background: #161b22; gridline-color: #30363d; }"
    "QHeaderView::section { background: #22272e; color: #8b949e; border: 0; }"
    "QProgressBar { border: 1px solid #444c56; border-radius: 3px; text-align: center; }"
    "QProgressBar::chunk { background: #1f6feb; }"
    "QStatusBar { background: #161b22; }"
    "QCheckBox::indicator { width: 12px; height: 12px; border: 1px solid #768390; border-radius: 2px;"
    " background: #2d333b; }"
    "QCheckBox::indicator:checked { background: #1f6feb; border-color: #58a6ff; }"
)


class TypingFirst(QObject):
    """An event filter for a widget that takes typed keys (a combo box selects its item by the first letters):
    a key without Ctrl, Alt or Meta goes to the widget, not to the window's one-key shortcuts (B, E, O, 1...)."""

    COMMAND_KEYS = (Qt.KeyboardModifier.ControlModifier | Qt.KeyboardModifier.AltModifier
                    | Qt.KeyboardModifier.MetaModifier)

    def eventFilter(self, obj, event) -> bool:
        if (event.type() == QEvent.Type.ShortcutOverride and event.text().isprintable() and event.text()
                and not event.modifiers() & self.COMMAND_KEYS):
            event.accept()  # (delivered to the widget as a key press)
            return True
        return False


class KeysBackAfterSteps(QObject):
    """An event filter for a spin box: stepped with its arrows or the wheel, it hands the keys back
    (``give_back()``), as it does once a value typed in is confirmed. The click on an arrow gave it the focus, and
    it kept B, E, [, ] and Ctrl+Z for its text until a canvas was clicked, which paints."""

    def __init__(self, give_back, parent: QObject | None = None):
        super().__init__(parent)
        self._give_back = give_back

    def eventFilter(self, obj, event) -> bool:
        # (a click into the text goes to the box's line edit, not here: the keys stay with the box for typing)
        if event.type() in (QEvent.Type.MouseButtonRelease, QEvent.Type.Wheel):
            self._give_back()
        return False


def make_action(w, text: str, slot, shortcut=None, checkable: bool = False, checked: bool = False,
                tip: str = "") -> QAction:
    """A window-wide action: ``slot()`` when triggered, or ``slot(on)`` when ``checkable``."""
    a = QAction(text, w)
    if shortcut is not None:
        if isinstance(shortcut, (list, tuple)):
            a.setShortcuts([QKeySequence(s) for s in shortcut])
        else:
            a.setShortcut(QKeySequence(shortcut))
        a.setShortcutContext(Qt.ShortcutContext.ApplicationShortcut)
    if checkable:
        a.setCheckable(True)
        a.setChecked(checked)
        a.toggled.connect(slot)
    else:
        a.triggered.connect(lambda _=False: slot())
    if tip:
        a.setToolTip(tip)
        a.setStatusTip(tip)
    w.addAction(a)
    return a


def build_actions(w) -> dict:
    """The menus and toolbars of ``w`` (a :class:`MainWindow`); returns the actions by name."""
    def A(*args, **kw):
        return make_action(w, *args, **kw)

    act = {}
    act["new"] = A("New session", w.new_session, QKeySequence.StandardKey.New,
                   tip="Start an empty drawing in every subject (asks first where the drawing is not saved)")
    act["open"] = A("Open session…", lambda: w.open_session(confirm=True), QKeySequence.StandardKey.Open)
    act["save"] = A("Save session", lambda: w.save_session(), QKeySequence.StandardKey.Save,
                    tip="Save to the session file opened or saved last (the first time, ask for one)")
    act["save_as"] = A("Save session as…", lambda: w.save_session(ask=True), QKeySequence.StandardKey.SaveAs)
    act["import_scan"] = A("Import scan…", lambda: w.import_scan(), "Ctrl+I")
    act["load_front"] = A("Load frontal mask…", lambda: w.load_mask_image("front"))
    act["load_lateral"] = A("Load lateral mask…", lambda: w.load_mask_image("lateral"))
    act["save_masks"] = A("Save masks (PNG)…", lambda: w.export("masks"))
    act["export_obj"] = A("Export OBJ…", lambda: w.export("obj"), "Ctrl+E")
    act["export_skeleton"] = A("Export skeleton JSON…", lambda: w.export("skeleton"))
    act["export_measurements"] = A("Export measurements CSV…", lambda: w.export("measurements"))
    act["quit"] = A("Quit", w.close, QKeySequence.StandardKey.Quit)
    act["undo"] = A("Undo", w.undo, "Ctrl+Z", tip="Undo the last stroke (Ctrl+Z)")
    act["redo"] = A("Redo", w.redo, ["Ctrl+Shift+Z", "Ctrl+Y"], tip="Redo (Ctrl+Shift+Z)")
    act["clear"] = A("Clear", lambda: w.clear_view(),
                     tip="Clear the current canvas (framed: the one last painted on, or a mask loaded or dropped "
                         "into); the Delete key clears the one under the pointer")
    # The key is no shortcut of the action: a menu opened from the keyboard leaves the pointer on a canvas, and
    # the menu's Clear must act on the current canvas, as it says (the key alone acts where the pointer is).
    QShortcut(QKeySequence(QKeySequence.StandardKey.Delete), w, lambda: w.clear_view(w.view_under_pointer()))
    act["fill_holes"] = A("Fill holes", lambda: w.fill_holes(),
                          tip="Fill the background that the body encloses, in the current canvas")
    act["invert"] = A("Invert", lambda: w.invert_view(), tip="Swap body and background in the current canvas")
    act["clear_all"] = A("Clear both views", w.clear_all)
    act["mean"] = A("Start from the mean body", w.start_from_mean,
                    tip="Replace both masks by the mean body's masks")
    act["use_ghost"] = A("Use ghost", w.use_ghost, tip="Copy the predicted silhouette into the empty view")
    act["smaller"] = A("Smaller brush", lambda: w.scale_brush(1 / 1.2), "[")
    act["larger"] = A("Larger brush", lambda: w.scale_brush(1.2), "]")
    tools = QActionGroup(w)
    act["brush"] = A("Brush", lambda on: on and w.set_tool("brush"), "B", checkable=True, checked=True)
    act["eraser"] = A("Eraser", lambda on: on and w.set_tool("eraser"), "E", checkable=True)
    tools.addAction(act["brush"])
    tools.addAction(act["eraser"])
    act["mirror"] = A("Mirror L/R", w.set_mirror, "M", checkable=True,
                      tip="Paint the frontal view symmetrically")
    act["outline"] = A("Outline", lambda on: w._toggle_canvas(outline=on), checkable=True, checked=True,
                       tip="The predicted body's silhouette over the masks")
    act["joints"] = A("Joints", lambda on: w._toggle_canvas(joints=on), checkable=True, checked=True,
                      tip="The projected skeleton joints over the masks")
    act["ghost"] = A("Ghost", lambda on: w._toggle_canvas(ghost=on), checkable=True, checked=True,
                     tip="When one view is drawn, the predicted other view")
    act["skeleton"] = A("Skeleton", w.body_view.set_skeleton_visible, "K", checkable=True,
                        tip="Bones and joints in the 3D view")
    act["show_scan"] = A("Show scan", w.body_view.set_scan_visible, checkable=True, checked=True,
                         tip="The imported scan, translucent, round the body fitted onto it")
    act["show_scan"].setEnabled(False)  # (until a scan is imported)
    act["pin"] = A("Pin as reference", w.pin_reference, "P",
                   tip="Keep the current body as the reference for the heatmap and the overlap")
    act["overlap"] = A("Overlap", w.body_view.set_overlap, "O", checkable=True, tip=OVERLAP_TIP)
    act["refine"] = A("Refine", w.refine, "Ctrl+R")
    act["reload"] = A("Reload networks", w.reload_networks,
                      tip="Load the weights again (e.g. after newer ones were installed)")
    for i, name in enumerate(("front", "side", "three-quarter")):
        act[f"cam_{name}"] = A(f"Camera: {name}", lambda n=name: w.body_view.camera_preset(n), str(i + 1))

    m = w.menuBar()
    file_menu = m.addMenu("&File")
    for k in ("new", "open", "save", "save_as", None, "load_front", "load_lateral", "save_masks", None, "import_scan", None,
              "export_obj", "export_skeleton", "export_measurements", None, "quit"):
        file_menu.addSeparator() if k is None else file_menu.addAction(act[k])
    edit = m.addMenu("&Edit")
    for k in ("undo", "redo", None, "clear", "fill_holes", "invert", "clear_all", "mean", "use_ghost", None, "brush",
              "eraser", "mirror", "smaller", "larger"):
        edit.addSeparator() if k is None else edit.addAction(act[k])
    view = m.addMenu("&View")
    for k in ("outline", "joints", "ghost", None, "skeleton", "overlap", "show_scan", None, "cam_front", "cam_side",
              "cam_three-quarter"):
        view.addSeparator() if k is None else view.addAction(act[k])
    body = m.addMenu("&Body")
    for k in ("pin", "refine", None, "reload"):
        body.addSeparator() if k is None else body.addAction(act[k])

    tb = w.addToolBar("Tools")
    tb.setObjectName("tools")
    tb.setMovable(False)
    for k in ("brush", "eraser", "mirror"):
        tb.addAction(act[k])
    w.radius_spin = QDoubleSpinBox(w)
    w.radius_spin.setRange(0.5, 64.0)
    w.radius_spin.setDecimals(1)
    w.radius_spin.setPrefix("r ")
    w.radius_spin.setSuffix(" px")
    w.radius_spin.setToolTip("Brush radius ([ and ], or the mouse wheel over a canvas)")
    w.radius_spin.setValue(w.subjects["A"].docs["front"].radius_px)
    w.radius_spin.valueChanged.connect(w.set_radius)
    # Typed in and confirmed, the keys go back to the canvas (the box kept B, E, [, ] and Ctrl+Z for its own text
    # until a canvas was clicked). Not when the box lost the focus to another (a click into the stature's text).
    w.radius_spin.editingFinished.connect(lambda: w.radius_spin.hasFocus() and w.focus_canvas())
    tb.addWidget(w.radius_spin)
    tb.addSeparator()
    for k in ("undo", "redo", "clear", "mean", "use_ghost"):
        tb.addAction(act[k])
    w.addToolBarBreak()
    tb = w.addToolBar("Show")
    tb.setObjectName("show")
    tb.setMovable(False)
    tb.addWidget(QLabel(" On the masks: ", w))
    for k in ("outline", "joints", "ghost"):
        tb.addAction(act[k])
    tb.addSeparator()
    tb.addWidget(QLabel(" 3D: ", w))
    for k in ("skeleton", "pin", "overlap", "show_scan"):
        tb.addAction(act[k])
    tb.addSeparator()
    tb.addWidget(QLabel(" Heatmap ", w))
    w.heatmap_combo = QComboBox(w)
    w.heatmap_combo.addItems(HEATMAPS)
    w.heatmap_combo.setToolTip("auto: distance to the scan if one is loaded, else to the pinned reference, "
                                  "else the silhouette disagreement with the drawn masks")
    w.heatmap_combo.currentTextChanged.connect(w.set_heatmap_mode)
    tb.addWidget(w.heatmap_combo)
    tb.addWidget(QLabel(" Net ", w))
    w.net_combo = QComboBox(w)
    w.net_combo.addItems(["auto", "frontal", "lateral", "joint"])
    w.net_combo.currentTextChanged.connect(w.set_net)
    tb.addWidget(w.net_combo)
    tb.addWidget(QLabel(" Side ", w))
    w.layout_combo = QComboBox(w)
    w.layout_combo.addItems(list(LAYOUT_CHOICES))
    w.layout_combo.setToolTip("what the side (lateral) mask shows: the whole silhouette with the arms (whole), or the "
                              "paper's layout without the arms and the right leg (paper); each has its own weights. "
                              "auto: read from the mask")
    w.layout_combo.currentTextChanged.connect(w.set_layout_choice)
    tb.addWidget(w.layout_combo)
    w._typing_first = TypingFirst(w)
    for combo in w.findChildren(QComboBox):  # (the toolbar's and the panels': the Scan panel's Unit, Up, Facing)
        combo.installEventFilter(w._typing_first)
        # An item picked with the mouse leaves the keys where they were (with the canvas), as a tool button does;
        # the box takes them when tabbed to, to be typed in.
        combo.setFocusPolicy(Qt.FocusPolicy.TabFocus)
    w._keys_back = KeysBackAfterSteps(w.focus_canvas, w)
    for spin in w.findChildren(QAbstractSpinBox):  # (the brush radius, the Export panel's stature)
        spin.installEventFilter(w._keys_back)
    return act
