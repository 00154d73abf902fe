"""The main window: two mask canvases, the 3D view, the panels; wires models, views and the worker.

Flow: a canvas edits its :class:`MaskDocument`; the document's change event
reaches :meth:`MainWindow._on_document_changed`, which asks the worker for a
prediction (throttled during a drag, at once when a stroke ends); results
come back as signals and update the 3D view, the canvases' overlays and the
panels. Nothing slow runs here: see :mod:`workers`.

The menus and toolbars are built in :mod:`actions`, the session files and
autosave live in :mod:`sessions`, a subject's model in :mod:`subjects`.
"""

from __future__ import annotations

import functools
import sys
import time
import traceback
from pathlib import Path
from typing import Callable

import numpy as np
from PySide6.QtCore import QPoint, QRectF, Qt, QTimer
from PySide6.QtGui import QImage, QPainter
from PySide6.QtWidgets import (
    QFileDialog,
    QHBoxLayout,
    QLabel,
    QMainWindow,
    QMessageBox,
    QScrollArea,
    QSplitter,
    QVBoxLayout,
    QWidget,
)

from shapemask_studio.app.actions import HEATMAPS, OVERLAP_SCAN_TIP, OVERLAP_TIP, STYLE_SHEET, build_actions
from shapemask_studio.app.canvas import MaskCanvas, make_native
from shapemask_studio.app.document import DEFAULT_SHAPE, DocumentChange, MaskDocument, resample_mask
from shapemask_studio.app.panels import (KEEP_SWAP_TEXT, ExportPanel, MeasurementsPanel, RefinePanel, ScanPanel,
                                         SubjectsPanel)
from shapemask_studio.app.sessions import (AUTOSAVE_DELAY_MS, AUTOSAVE_MAX_WAIT_S, AUTOSAVE_NAME, SessionMixin,
                                           default_autosave_dir)
from shapemask_studio.app.subjects import SUBJECTS, VIEWS, Subject
from shapemask_studio.app.view3d import BodyView
from shapemask_studio.app.workers import Extras, LiveRequest, LiveResult, Worker
from shapemask_studio.core.body_space import MM_PER_UNIT
from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.export import MAX_HEIGHT_CM, MIN_HEIGHT_CM
from shapemask_studio.core.masks import fill_enclosed, poor_fit
from shapemask_studio.core.session import SESSION_SUFFIX

APP_NAME = "ShapeMask Studio"
VIEW_TITLES = {"front": "Frontal", "lateral": "Lateral"}
NET_LABELS = {"frontal": "Frontal", "lateral": "Lateral", "joint": "Joint", "coeffs": "—", "refined": "Refined"}
#: the colour bar's titles: the silhouette and reference maps are in mm at the 1.70 m every body is drawn at, the
#: scan's in the scan's own mm
HEATMAP_TITLES = {"silhouette": "silhouette\nmm at 1.70 m", "reference": "vs reference\nmm at 1.70 m",
                  "scan": "to scan\nmm"}
#: why a heatmap chosen in the box shows nothing, said in the status bar
HEATMAP_UNMEASURED = {"reference": 'Heatmap "reference": no reference is pinned; pin a body first (Body > Pin as '
                                   'reference, P)',
                      "scan": 'Heatmap "scan": no scan is loaded; import one first (File > Import scan…, Ctrl+I)',
                      "scan_other": 'Heatmap "scan": the scan loaded is another subject\'s; import one into this '
                                    'subject to measure its body against it'}
LIVE_INTERVAL_MS = 50  #: during a drag, masks go to the worker at most this often
PAINTING_RENDER_GAP_MS = 200  #: while the user paints, 3D renders leave at least this gap for the brush
PAINTING_ACTIVE_S = 0.3  #: the user counts as painting this long after the last brush dab
AUTO_REFINE_PAUSE_MS = 400  #: "Refine when I pause": the pause after a stroke's body that starts a refinement
MESH_SUFFIXES = {".obj", ".ply", ".stl", ".off", ".glb", ".gltf"}
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".tga", ".gif"}


#: the jobs whose results change what the window shows: it is not settled while one of them is pending
#: (the worker can be idle before a finished job's result has reached the window)
_SHOWN_JOBS = frozenset({"space", "model", "mask_image", "scan", "session_read", "swap", "refine"})
_MASK_JOBS = frozenset({"mask_image", "scan", "session_read"})  #: jobs whose result replaces masks


def _file_notes(steps: list) -> list[str]:
    """The canvas's short notes of what a mask file's repairs found that its canvas's own cannot see again:
    the file's body cut off by its edge, a small image, other figures dropped."""
    notes = []
    for s in steps:
        if s["step"] == "touches_edge":
            notes.append(f"the file's body runs into its {' and '.join(s['edges'])} edge: cut off?")
        elif s["step"] == "small_body":
            notes.append(f"the file's body is {s['rows']} px tall: coarse")
        elif s["step"] == "keep_largest_figure":
            notes.append(f"the file held {s['figures']} figures: the largest is used")
    return notes


class MainWindow(SessionMixin, QMainWindow):
    """ShapeMask Studio's window.

    Parameters
    ----------
    predictor_loader : () -> Predictor, run on the worker (default ``Predictor.load(freeze=True)``)
    space_loader : () -> BodySpace (default ``BodySpace.load``)
    autosave_dir : folder of the autosave file (default ``$SHAPEMASK_AUTOSAVE_DIR`` or the per-user data folder);
        ``False`` turns autosave off
    recovery : what to do with an autosave found at start: "ask", "restore" or "discard"
    doc_shape : size of the painted masks
    """

    def __init__(self, predictor_loader=None, space_loader=None, autosave_dir=None, recovery: str = "ask",
                 doc_shape=DEFAULT_SHAPE, parent=None):
        super().__init__(parent)
        self.setWindowTitle(APP_NAME)
        self.setAcceptDrops(True)
        self.doc_shape = tuple(doc_shape)
        self.subjects = {n: Subject.create(n, self.doc_shape) for n in SUBJECTS}
        self.active = "A"
        self.space = None
        self.space_info = None
        self._model_mean_masks = None  # the mean body's masks drawn by the loaded weights' renderer
        self._mean_laterals: dict = {}  # its side mask in the other layouts the weights read
        self._mean_pending = None  # (subject, mask versions) of a "start from the mean body" that waits for them
        self.lateral_layout = None  # what the loaded networks' lateral masks show (core.masks.LATERAL_LAYOUTS)
        self.other_layouts: tuple[str, ...] = ()  # the other layouts the loaded weights read (Predictor.for_layout)
        self.model_ready = False
        self.model_error = ""
        self.scan = None
        self.scan_name = ""
        self.space_error = ""  # why the body space could not be loaded ("" once it is)
        self.session_path: str | None = None  # the session file opened or saved last (File > Save writes there)
        self.scan_path: str | None = None  # the scan imported last (again with the Scan panel's unit, up, facing)
        self.scan_subject: str | None = None  # the subject whose masks it gave (again into it)
        self.scan_owner: str | None = None  # the subject whose masks the loaded scan gave: its bodies are fitted onto it
        self._scan_frame_for: str | None = None  # the scan the Scan panel's unit, up and facing were used for
        self._scan_fit_checked = None  # the scan whose fitted body's distance to it was looked into
        self._scan_job: int | None = None  # the scan import that counts: an older one, or a removed one, is dropped
        self.reference_coeffs: np.ndarray | None = None
        self.reference_vertices: np.ndarray | None = None
        self.heatmap_mode = "auto"
        self._heatmap_unmeasured: str | None = None  # the heatmap chosen that has nothing to measure against
        self.net = "auto"
        self.layout_choice = "auto"  # the lateral masks' layout, or "auto": read from each mask (the "Side" box)
        self.errors: list[str] = []  # every error shown to the user, for tests and logs
        self.latencies_ms: list[float] = []  # stroke release -> new mesh rendered
        self.last_latency_ms: float | None = None
        self.dropped_results = 0
        self._release_t: dict[int, float] = {}
        self._latency_t: float | None = None  # release time of the body waiting for its render
        self._undrawn_job: int | None = None  # the prediction whose body waits for its render
        self._last_paint_t = 0.0
        self._stroke_request: int | None = None
        self._after_stroke: list[Callable[[], None]] = []  # what replaces masks, waiting for a stroke's end
        self._jobs: dict[int, str] = {}
        self._mask_target: dict[int, str] = {}  # job (a mask image, a scan) -> the subject its masks go to
        self._stale_mask_files: dict[int, list[str]] = {}  # export job -> older mask files it leaves (empty views)
        self._refine_job: int | None = None
        self._refine_auto = False  # whether the running refinement was started by "Refine when I pause"
        self._refine_masks: tuple | None = None  # (subject, mask versions) the running refinement fits
        self._swap_kind = "lateral"
        self.swap_result: dict | None = None  # the bodies of the last swap shown
        self._swap_versions: dict[str, tuple] = {}  # the subjects' mask versions the shown swap was made from
        self._swap_settings: tuple = ()  # the net and lateral layout it was made with
        self._boxes: list[QMessageBox] = []
        self._closing = False
        self._autosave_dirty = False
        self._dirty_since = 0.0  # when the first change not autosaved yet was made (time.monotonic)
        self._save_versions: dict[int, tuple] = {}  # session write job -> the saved_state() it saves
        self._saved_versions: tuple | None = None  # the saved_state() the last session written holds
        #: ask before a close that would lose a drawing no file holds (no autosave here, or it fails)
        self.confirm_close_unsaved = True
        self._close_confirmed = False  # the user chose "Discard" in that question
        self._close_box: QMessageBox | None = None
        self._after_save: dict[int, Callable[[], None]] = {}  # session write job -> what waits for it (a close, an open)
        self._reference_unchecked: tuple | None = None  # (body space made in,): a session reference not checked yet

        self.worker = Worker(predictor_loader, space_loader, parent=self)
        qc = Qt.ConnectionType.QueuedConnection
        self.worker.finished.connect(self._on_job_finished, qc)
        self.worker.failed.connect(self._on_job_failed, qc)
        self.worker.progress.connect(self._on_job_progress, qc)

        self._build_ui()
        for subj in self.subjects.values():
            for doc in subj.docs.values():
                doc.events.changed.connect(lambda ev, s=subj.name: self._on_document_changed(s, ev))

        self._live_timer = QTimer(self)
        self._live_timer.setSingleShot(True)
        self._live_timer.setInterval(LIVE_INTERVAL_MS)
        self._live_timer.timeout.connect(self._send_live)
        self._autosave_timer = QTimer(self)
        self._autosave_timer.setSingleShot(True)
        self._autosave_timer.setInterval(AUTOSAVE_DELAY_MS)
        self._autosave_timer.timeout.connect(self.autosave_now)
        self._controls_timer = QTimer(self)
        self._controls_timer.setSingleShot(True)
        self._controls_timer.setInterval(0)
        self._controls_timer.timeout.connect(self._update_controls)
        self._auto_refine_timer = QTimer(self)
        self._auto_refine_timer.setSingleShot(True)
        self._auto_refine_timer.setInterval(AUTO_REFINE_PAUSE_MS)
        self._auto_refine_timer.timeout.connect(self._auto_refine)
        self._show_subject(self.active)
        self._autosave_lock = None
        if autosave_dir is False:
            self.autosave_path = None
        else:
            self.autosave_path = self._claim_autosave(Path(autosave_dir or default_autosave_dir()))

        self._jobs[self.worker.load_space(self.doc_shape)] = "space"
        self._jobs[self.worker.load_model(self.doc_shape)] = "model"
        self.model_label.setText("Networks: loading…")
        if self.autosave_path is not None:
            self._offer_recovery(recovery)

    # ================================================================== UI
    def _build_ui(self) -> None:
        self.resize(1560, 920)
        self.canvases = {v: MaskCanvas(VIEW_TITLES[v], self) for v in VIEWS}
        self._set_current_view("front")
        for v, c in self.canvases.items():
            c.stroke_finished.connect(self._on_stroke_finished)
            c.activated.connect(self._on_canvas_activated)
            c.files_dropped.connect(self._on_files_dropped)
        left = QWidget(self)
        row = QHBoxLayout(left)
        row.setContentsMargins(2, 2, 2, 2)
        row.setSpacing(4)
        for c in self.canvases.values():
            row.addWidget(c, 1)
        self.body_view = BodyView(self)
        self.body_view.rendered.connect(self._on_rendered)
        self.splitter = QSplitter(Qt.Orientation.Horizontal, self)
        self.splitter.addWidget(left)
        self.splitter.addWidget(self.body_view)
        self.splitter.setStretchFactor(0, 3)
        self.splitter.setStretchFactor(1, 2)
        self.splitter.setSizes([780, 480])

        self.measurements = MeasurementsPanel(self)
        self.subjects_panel = SubjectsPanel(SUBJECTS, self)
        self.scan_panel = ScanPanel(self)
        self.export_panel = ExportPanel(self)
        self.refine_panel = RefinePanel(self)
        side = QWidget(self)
        col = QVBoxLayout(side)
        col.setContentsMargins(4, 4, 4, 4)
        for w in (self.subjects_panel, self.measurements, self.refine_panel, self.scan_panel, self.export_panel):
            col.addWidget(w)
        col.addStretch(1)
        scroll = QScrollArea(self)
        scroll.setWidget(side)
        scroll.setWidgetResizable(True)
        # as wide as the panels need beside a vertical scroll bar (at 300 px a horizontal one cut their right edge)
        need = side.minimumSizeHint().width() + scroll.verticalScrollBar().sizeHint().width() + 2 * scroll.frameWidth()
        scroll.setMinimumWidth(max(300, need))
        scroll.setMaximumWidth(max(340, need + 20))
        scroll.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)  # (a few px at most to scroll)
        make_native(scroll)
        central = QWidget(self)
        outer = QHBoxLayout(central)
        outer.setContentsMargins(0, 0, 0, 0)
        outer.addWidget(self.splitter, 1)
        outer.addWidget(scroll)
        self.setCentralWidget(central)

        self.subjects_panel.subject_selected.connect(self._show_subject)
        self.subjects_panel.swap_requested.connect(self.swap)
        self.subjects_panel.comparison_closed.connect(self.end_comparison)
        self.subjects_panel.swap_kept.connect(self.keep_swap)
        self.scan_panel.import_requested.connect(lambda: self.import_scan())
        self.scan_panel.remove_requested.connect(self.remove_scan)
        self.scan_panel.frame_changed.connect(self._on_scan_frame_changed)
        self.export_panel.export_requested.connect(self._on_export_requested)
        self.export_panel.height_changed.connect(self._on_height_changed)
        self.refine_panel.refine_requested.connect(self.refine)
        self.refine_panel.cancel_requested.connect(self.cancel_refine)

        self.act = build_actions(self)
        self.model_label = QLabel("", self)
        self.net_label = QLabel("Net: —", self)
        self.latency_label = QLabel("", self)
        for w in (self.model_label, self.net_label, self.latency_label):
            w.setContentsMargins(8, 0, 8, 0)
            self.statusBar().addPermanentWidget(w)
        make_native(self.statusBar())
        self.setStyleSheet(STYLE_SHEET)

    # ========================================================= properties
    @property
    def subject(self) -> Subject:
        return self.subjects[self.active]

    @property
    def height_cm(self) -> float:
        """The shown subject's stature (the Export panel's)."""
        return self.subject.height_cm

    def set_stature(self, subj: Subject, height_cm: float) -> None:
        """Set a subject's stature, shown in the Export panel where it is the subject shown. Nothing is measured
        again here: the caller does that, or asks for new bodies."""
        subj.height_cm = round(float(height_cm), 1)  # (as the spin box holds it: what the user sees is used)
        if subj.name == self.active:
            self._show_stature(subj)

    def _show_stature(self, subj: Subject) -> None:
        box = self.export_panel.height_cm
        box.blockSignals(True)  # (showing a subject's stature changes none)
        box.setValue(subj.height_cm)
        box.blockSignals(False)

    @property
    def current_view(self) -> str:
        """The view of the current canvas (highlighted): the one last painted on, or a mask loaded or dropped into."""
        return self._current_view

    def _set_current_view(self, view: str) -> None:
        self._current_view = view
        for v, c in self.canvases.items():
            c.set_current(v == view)

    def view_under_pointer(self) -> str | None:
        """The view of the canvas under the pointer (None when it is on neither): where the Delete key clears."""
        return next((v for v, c in self.canvases.items() if c.under_pointer), None)

    def document(self, view: str, subject: str | None = None) -> MaskDocument:
        return self.subjects[subject or self.active].docs[view]

    # ============================================================ errors
    def show_error(self, message: str, title: str = "ShapeMask Studio", modal_box: bool = True,
                   after_stroke: bool = False) -> None:
        """Tell the user; never raises, never blocks (the box is window-modal and opened, not exec'd).

        ``after_stroke``: the error of a background job, not of what the user just did: while a stroke is
        drawn, the status bar says it at once and the box opens at the stroke's end (a box takes the mouse:
        it would end the stroke mid-drag). The box of the user's own action ends the stroke.
        """
        self.errors.append(message)
        self.statusBar().showMessage(message, 15000)
        if not modal_box or self._closing:
            return
        if after_stroke and self._painting():
            self._after_stroke.append(functools.partial(self._open_box, message, title))
        else:
            self._open_box(message, title)

    def _open_box(self, message: str, title: str) -> None:
        self._end_strokes()
        box = QMessageBox(QMessageBox.Icon.Warning, title, message, QMessageBox.StandardButton.Ok, self)
        box.setAttribute(Qt.WidgetAttribute.WA_DeleteOnClose)
        box.finished.connect(lambda _r, b=box: b in self._boxes and self._boxes.remove(b))
        self._boxes.append(box)
        box.open()

    def _end_strokes(self) -> None:
        """Before a box or a dialog opens: it takes the mouse, so a stroke's release would never reach its
        canvas. The stroke ends here (and what waits for its end comes in)."""
        for c in getattr(self, "canvases", {}).values():
            c.end_stroke()

    def _guard(self, what: str, fn, *args):
        """Run a user action; a ShapeMaskError or a bug becomes a message, never a crash."""
        try:
            return fn(*args)
        except ShapeMaskError as exc:
            self.show_error(str(exc), what)
        except Exception as exc:  # a bug: report it, keep the drawing
            traceback.print_exc()
            self.show_error(f"{what} failed: {type(exc).__name__}: {exc}", what)
        return None

    # ====================================================== subjects/docs
    def _show_subject(self, name: str) -> None:
        self._auto_refine_timer.stop()  # the pause it waits for was on the other subject's drawing
        self.active = name
        subj = self.subjects[name]
        self._show_stature(subj)
        for v, c in self.canvases.items():
            c.set_document(subj.docs[v])
        self.subjects_panel.select(name)
        self._update_controls()
        self._apply_shown(subj)

    def _update_controls(self) -> None:
        """Undo and Redo are enabled where the active subject has a step to undo or redo, the swaps where both
        subjects have both views drawn; the title marks unsaved changes."""
        history = self.subject.history
        self.act["undo"].setEnabled(history.can_undo)
        self.act["redo"].setEnabled(history.can_redo)
        drawn = all(not d.is_empty for subj in self.subjects.values() for d in subj.docs.values())
        for button in (self.subjects_panel.swap_lateral, self.subjects_panel.swap_front):
            button.setEnabled(drawn)
        self.update_title()

    def _on_document_changed(self, subject: str, ev: DocumentChange) -> None:
        if ev.kind == "settings":
            # The wheel changes one document's radius: keep all of them and the spin box in step.
            if abs(ev.document.radius_px - self.radius_spin.value()) > 1e-6:
                self.set_radius(ev.document.radius_px)
            return
        subj = self.subjects[subject]
        if self.body_view.comparing and ev.mask_changed:
            self.end_comparison()
        if ev.kind in ("paint", "stroke"):
            self._last_paint_t = time.perf_counter()
        if ev.kind == "paint":
            self.worker.brush_down.set()
            if not self._live_timer.isActive():
                self._live_timer.start()
            return
        # (from the event loop: the history files a step after its documents have changed, a step of both
        # views, e.g. the mean body, once both have, and an undo after its document has)
        self._controls_timer.start()
        self.worker.brush_down.clear()  # a stroke's end, a cancelled stroke, an undo...: no stroke is being drawn
        self._live_timer.stop()
        rid = self._request(subj)
        if ev.kind == "stroke":
            self._stroke_request = rid
        if ev.mask_changed:
            if not self._autosave_dirty:
                self._dirty_since = time.monotonic()
            self._autosave_dirty = True
            # 2 s after the last change, but a user who never pauses that long is saved every 30 s
            if self.autosave_path is not None and (not self._autosave_timer.isActive()
                                                   or time.monotonic() - self._dirty_since < AUTOSAVE_MAX_WAIT_S):
                self._autosave_timer.start()

    def focus_canvas(self) -> None:
        """Give the keys (the one-key shortcuts, Ctrl+Z) to the current canvas."""
        self.canvases[self.current_view].setFocus()

    def _on_canvas_activated(self, view: str) -> None:
        self._set_current_view(view)

    def _on_stroke_finished(self, t_release: float) -> None:
        if self._stroke_request:
            self._release_t[self._stroke_request] = t_release
        self._stroke_request = None
        if self._after_stroke and not self._painting():
            waiting, self._after_stroke = self._after_stroke, []
            for then in waiting:  # (in the order they came)
                then()

    def _painting(self) -> bool:
        """A mouse button is held on a canvas: a stroke is being drawn."""
        return any(c.painting for c in self.canvases.values())

    def _send_live(self) -> None:
        # During a drag: the body only; overlays, error maps and measurements follow the stroke's end.
        self._request(self.subject, extras=False)

    def _request(self, subj: Subject, extras: bool = True) -> int | None:
        """Send the subject's masks to the worker (latest wins); show the mean body when nothing is drawn."""
        drawn = subj.drawn()
        if not drawn:
            subj.min_valid_id = self.worker.next_id  # drop anything in flight
            subj.latest_id = -1  # (no job's: next_id is the next request's, maybe another subject's)
            subj.shown, subj.extras, subj.error = None, None, ""
            if subj.name == self.active:
                self._apply_shown(subj)
            return None
        if not self.model_ready:
            return None
        self._auto_refine_timer.stop()
        if self._refine_job is not None and self._refine_masks[0] == subj.name \
                and self._refine_masks[1] != subj.versions():
            self.worker.cancel(self._refine_job)  # it fits masks that are gone: free the worker for these
        req = LiveRequest(subj.name, drawn.get("front"), drawn.get("lateral"), net=self.net,
                          height_cm=subj.height_cm, scan=self.scan_of(subj), versions=subj.versions(), extras=extras,
                          lateral_layout=self.layout_choice)
        rid = self.worker.predict(req)
        subj.latest_id = rid
        return rid

    def _request_all(self) -> None:
        for subj in self.subjects.values():
            self._request(subj)

    # =========================================================== results
    def _on_job_finished(self, job_id: int, kind: str, result) -> None:
        handler = getattr(self, f"_on_{kind}", None)
        if kind != "prediction":  # a prediction job delivers its extras after it
            self._jobs.pop(job_id, None)
        if handler is None:
            return
        show = functools.partial(self._guard, f"showing the {kind}", handler, job_id, result)
        if kind in _MASK_JOBS and self._painting():
            # Masks that arrive while the button is held wait for the release: replaced mid-stroke, the mask
            # would end the stroke in two undo steps and the rest of the drag would paint over the new mask.
            self._after_stroke.append(show)
            return
        show()

    def _on_job_failed(self, job_id: int, kind: str, message: str) -> None:
        self._jobs.pop(job_id, None)
        self._mask_target.pop(job_id, None)
        self._stale_mask_files.pop(job_id, None)
        self._save_versions.pop(job_id, None)  # (a session file not written saves nothing)
        self._after_save.pop(job_id, None)  # (nor lets what waited for it go on)
        if kind == "prediction":
            for subj in self.subjects.values():
                if job_id == subj.latest_id:
                    subj.error = message
                    if subj.name == self.active:
                        self._show_live_error(message)
            return
        if kind == "model":
            if self.model_ready:  # a reload failed: the networks loaded before still work
                self.model_label.setText("Networks: ready (reload failed)")
                self.show_error(f"The networks could not be reloaded: {message}", "Reload networks",
                                after_stroke=True)
                return
            self.model_error = message
            self.model_label.setText("Networks: not available")
            self.body_view.set_message(f"Networks not available: {message}\nYou can keep painting; "
                                       "install the weights, then use Body > Reload networks.")
            if not self.space_error:  # (one box at start: the body space's said what to restore)
                self.show_error(f"The networks could not be loaded: {message}\n\nYou can keep painting.",
                                "Networks not available", after_stroke=True)
            self._start_pending_mean()  # (the body space's mean masks)
            return
        if kind == "refine":
            if job_id != self._refine_job:
                return  # a cancel that came after the result
            self._refine_job = None
            self.refine_panel.set_running(False)
            self.refine_panel.set_progress(0, "cancelled" if message == "cancelled" else "failed")
            if message == "cancelled":
                if not self._refine_auto:  # (an automatic one gave way to a stroke: nothing to say)
                    self.statusBar().showMessage("Refinement cancelled", 5000)
                return
        if kind == "fit_hint":  # (a hint not found says nothing: the canvas marks the poor match already)
            return
        if kind == "scan":
            if job_id != self._scan_job:  # (stopped for a newer import, or the scan removed: nothing to say)
                return
            self._scan_job = None
        if kind == "autosave":
            self._autosave_dirty = True  # not written: try again (at the latest when the app closes)
            self.statusBar().showMessage(f"Autosave failed: {message}", 10000)
            self.errors.append(message)
            return
        if kind == "space":
            self.space_error = message
            message += "\n\nYou can keep painting; restore the file, then use Body > Reload networks."
        titles = {"space": "Body space", "scan": "Import scan", "swap": "Swap", "export": "Export",
                  "session_read": "Open session", "session_write": "Save session", "mask_image": "Load mask"}
        self.show_error(message, titles.get(kind, "ShapeMask Studio"), after_stroke=True)

    def _on_job_progress(self, job_id: int, fraction: float, message: str) -> None:
        if job_id == self._refine_job:
            self.refine_panel.set_progress(fraction, message)
        elif message:
            self.statusBar().showMessage(message, 3000)

    def _show_live_error(self, message: str) -> None:
        self.statusBar().showMessage(message, 8000)
        self.body_view.set_message(message)

    def _on_space(self, job_id: int, info) -> None:
        from shapemask_studio.core.skeleton import bones

        self.space_error = ""
        self.space_info = info
        self.space = info.space
        parents = np.asarray(self.space.joint_parents)
        b = bones(parents) if len(parents) else np.zeros((0, 2), np.int64)
        self.body_view.set_topology(self.space.faces, self.space.n_vertices, b, max(len(parents), 1),
                                    sample_vertices=self.space.mean)
        for c in self.canvases.values():
            c.set_bones(b)
        self.check_session_reference()
        if self.reference_coeffs is not None:
            self._set_reference_coeffs(self.reference_coeffs)
        self._apply_shown(self.subject)

    def _on_model(self, job_id: int, info) -> None:
        # the mean body's masks as these weights read them (their lateral layout; the body space's job
        # draws the paper's, before any weights are there)
        self._model_mean_masks = info.get("mean_masks") or self._model_mean_masks
        self._mean_laterals = info.get("mean_laterals") or {}  # other layouts' (the "Side" box)
        self.lateral_layout = info.get("info", {}).get("lateral_layout", "paper")
        # the layouts whose weights are there too (a lateral mask of one of them goes to its own weights)
        self.other_layouts = tuple(info.get("info", {}).get("other_layouts", ()))
        self.model_ready = True
        if self.model_error:  # (the failure's message may still be on the status bar)
            self.statusBar().showMessage("Networks loaded", 5000)
        self.model_error = ""
        self.model_label.setText("Networks: ready")
        self.body_view.set_message("")
        self._request_all()
        self._start_pending_mean()

    def _on_prediction(self, job_id: int, result: LiveResult) -> None:
        subj = self.subjects[result.key]
        # Stale: something newer is shown already, or the stroke has ended and its own body (the
        # release's request) follows within one prediction: drawing a drag's body now would delay it.
        if (job_id <= subj.shown_id or job_id < subj.min_valid_id
                or (subj.latest_id > job_id and subj.latest_id in self._release_t)):
            self.dropped_results += 1
            self.worker.body_drawn(job_id)
            return
        subj.shown, subj.shown_id, subj.error = result, job_id, ""
        if subj.name != self.active:
            self.worker.body_drawn(job_id)
            return
        self._latency_t = self._release_t.pop(job_id, None)
        self._undrawn_job = job_id  # its extras wait for the render (Worker.body_drawn)
        # A stroke's own body (sent at its release) is drawn at once; bodies of a drag give way to the brush.
        self._show_body(subj, stroke_end=self._latency_t is not None)
        # Older releases whose results were superseded will never render.
        for k in [k for k in self._release_t if k < job_id]:
            self._release_t.pop(k)
        self._update_status(subj)

    def _on_extras(self, job_id: int, extras: Extras) -> None:
        subj = self.subjects[extras.key]
        if job_id != subj.shown_id or subj.shown is None or job_id < subj.min_valid_id:
            return  # it belongs to a body no longer shown (another body, or the masks were cleared)
        subj.extras, subj.extras_id, subj.extras_error = extras, job_id, ""
        self._remeasure(subj)  # (where the stature changed while they were made)
        iou = extras.prediction.iou
        if subj.check_fit and iou and subj.body_is_current():
            subj.check_fit = False
            if poor_fit(iou):  # what, undone, would make it match: on the jobs lane
                self._jobs[self.worker.fit_hint(subj.name, extras.prediction, subj.versions())] = "fit_hint"
        if (subj.name == self.scan_owner and extras.scan_error_mm is not None and self._scan_fit_checked is not self.scan
                and subj.body_is_current()):
            self._check_scan_fit(subj, extras.scan_error_mm)
        if subj.name == self.active:
            self._apply_extras(subj)
            self._update_status(subj)  # (the caption's fit score is this body's now)
            if self.refine_panel.auto.isChecked():
                self._auto_refine_timer.start()

    def _check_scan_fit(self, subj: Subject, distances_mm: np.ndarray) -> None:
        """Once a scan's masks give their first body: say so where it lies far from the scan in places (a scan cut
        off at the feet is as tall as what is left, and so is the body, with no word)."""
        from shapemask_studio.core.scan_import import distance_warning

        self._scan_fit_checked = self.scan
        far = distance_warning(distances_mm)
        if far:
            message = f"Subject {subj.name}'s body: {far[0].upper()}{far[1:]}"
            self.errors.append(message)
            self.scan_panel.add_warning(far)
            self.statusBar().showMessage(message, 20000)

    def _on_fit_hint(self, job_id: int, result: dict) -> None:
        subj = self.subjects[result["key"]]
        if not result["hint"] or result["versions"] != subj.versions():  # (the masks changed since: not theirs)
            return
        message = f"Subject {subj.name}'s body matches its masks poorly: {result['hint']}. Fix the mask images"
        self.errors.append(message)
        self.statusBar().showMessage(message, 15000)

    def _on_extras_failed(self, job_id: int, result: dict) -> None:
        """The body is shown but what follows it could not be made: say so, and show none of an older body's."""
        subj = self.subjects[result["key"]]
        if job_id != subj.shown_id or subj.shown is None or job_id < subj.min_valid_id:
            return
        subj.extras, subj.extras_id, subj.extras_error = None, job_id, result["message"]
        message = f"The body is shown, but its overlays and measurements could not be made: {result['message']}"
        self.errors.append(message)
        if subj.name == self.active:
            for c in self.canvases.values():
                c.set_overlay(None)
            self.body_view.set_heatmap(None)
            self.body_view.request_render()  # (the older body's colours stay on screen until it renders)
            self.measurements.set_measurements(None, "Not measured: " + result["message"])
            self.statusBar().showMessage(message, 10000)

    def _settings_changed(self) -> None:
        """A setting that a session holds with the drawing changed (the stature, the net, the side layout, the
        reference): the autosave follows, as after a stroke."""
        if not self._autosave_dirty:
            self._dirty_since = time.monotonic()
        self._autosave_dirty = True
        if self.autosave_path is not None and not self._autosave_timer.isActive():
            self._autosave_timer.start()
        if hasattr(self, "_controls_timer"):  # (the settings are set while the window is built)
            self._controls_timer.start()  # (the title's unsaved mark)

    def _on_height_changed(self, height_cm: float) -> None:
        """The Export panel's stature changed: the shown subject's. Its body is measured again (the body stays
        as it is, refined or not); the other subject's stature and measurements stay."""
        subj = self.subject
        subj.height_cm = float(height_cm)
        self._settings_changed()
        self._remeasure(subj)

    def _remeasure(self, subj: Subject) -> None:
        ex = subj.extras
        if ex is not None and self.model_ready and not self._at_this_stature(subj, ex.height_cm):
            self.worker.measure(subj.name, subj.extras_id, ex.prediction.vertices, subj.height_cm)

    @staticmethod
    def _at_this_stature(subj: Subject, height_cm: float) -> bool:
        """Whether measurements made at ``height_cm`` are of the stature ``subj`` has now."""
        return abs(height_cm - subj.height_cm) <= 1e-6

    def _on_measurements(self, job_id: int, result: dict) -> None:
        subj = self.subjects.get(result["key"])
        if subj is None or subj.extras is None or subj.extras_id != result["for_id"] \
                or not self._at_this_stature(subj, result["height_cm"]):
            return  # another body is shown now, or the stature changed again (its measurement follows)
        ex = subj.extras
        ex.measurements, ex.measure_error, ex.height_cm = (result["measurements"], result["measure_error"],
                                                          result["height_cm"])
        if subj.name == self.active:
            self._show_measurements(ex)

    def _render_gap_ms(self, stroke_end: bool = False) -> float:
        """While the user paints, 3D renders (tens of ms on a software GL) give way to the brush.

        Bodies are then drawn at most every PAINTING_RENDER_GAP_MS; the body of a
        stroke's end (sent at its release) is drawn at once, unless another stroke
        has begun.
        """
        painting = self._painting()
        recent = not stroke_end and time.perf_counter() - self._last_paint_t < PAINTING_ACTIVE_S
        return PAINTING_RENDER_GAP_MS if (painting or recent) else 0.0

    def _on_rendered(self) -> None:
        if self._undrawn_job is not None:
            self.worker.body_drawn(self._undrawn_job)
            self._undrawn_job = None
        if self._latency_t is not None:
            self.last_latency_ms = (time.perf_counter() - self._latency_t) * 1e3
            self.latencies_ms.append(self.last_latency_ms)
            self._latency_t = None

    def _show_body(self, subj: Subject, stroke_end: bool = False) -> None:
        r = subj.shown
        self.body_view.set_message("")
        self.body_view.set_skeleton(r.prediction.joints if r.display_joints is None else r.display_joints)
        self._update_heatmap(subj, render=False)
        self.body_view.show_body(r.display_vertices, r.frame, min_interval_ms=self._render_gap_ms(stroke_end),
                                 normals=r.normals)

    def _apply_shown(self, subj: Subject) -> None:
        """Show what is known for a subject: its body (the mean body when nothing is drawn), overlays, panels."""
        if self.space is None:
            return
        if subj.shown is not None:
            self._show_body(subj)
            self._apply_extras(subj)
        else:
            if self.space.joint_mean is not None:
                self.body_view.set_skeleton(self.space.joint_mean)
            self.body_view.set_heatmap(None)
            for c in self.canvases.values():
                c.set_overlay(None)
            self.measurements.set_measurements(None, "Draw a mask (or start from the mean body) to see the body's "
                                               "measurements.")
            self.body_view.caption.setText("mean body")
            if not self.model_error:
                self.body_view.set_message("")  # (another subject's error; the networks' own stays)
            self.body_view.show_body(self.space.mean, "normalized")  # (renders, once, with all of the above)
        if subj.error:  # this subject's last prediction failed: say so over its (older) body
            self.body_view.set_message(subj.error)
        self._update_status(subj)

    def _apply_extras(self, subj: Subject) -> None:
        ex = subj.extras
        if ex is None:  # (none yet, or they failed): show none of the subject shown before
            for c in self.canvases.values():
                c.set_overlay(None)
            self.measurements.set_measurements(
                None, "Not measured: " + subj.extras_error if subj.extras_error else "Measuring…")
            return
        for v, c in self.canvases.items():
            c.set_overlay(ex.overlays.get(v))
        self._show_measurements(ex)
        self._update_heatmap(subj)

    def _show_measurements(self, ex: Extras) -> None:
        note = ex.measure_error or f"at a stature of {ex.height_cm:g} cm"
        self.measurements.set_measurements(ex.measurements, note)

    def _update_status(self, subj: Subject) -> None:
        r = subj.shown
        if r is None:
            self.net_label.setText("Net: —")
            return
        net = NET_LABELS.get(r.prediction.net, r.prediction.net)
        if r.prediction.lateral_layout and r.prediction.lateral_layout != self.lateral_layout:
            net += f" ({r.prediction.lateral_layout} lateral layout)"  # the other layout's weights made it
        self.net_label.setText(f"Net: {net}")
        lat = f"{self.last_latency_ms:.0f} ms" if self.last_latency_ms is not None else "—"
        self.latency_label.setText(
            f"latency {lat} (worker {r.worker_ms:.0f} ms, 3D {self.body_view.last_render_ms:.0f} ms)")
        iou = ""  # (the fit score of the body shown only: an older body's extras stand in for the rest)
        if subj.extras is not None and subj.extras_id == subj.shown_id and subj.extras.prediction.iou:
            iou = "  IoU " + " ".join(f"{k[0].upper()} {v:.2f}" for k, v in subj.extras.prediction.iou.items())
        self.body_view.caption.setText(f"subject {subj.name} · {net}{iou}")

    # =========================================================== heatmap
    def effective_heatmap(self, subj: Subject | None = None) -> str:
        subj = subj or self.subject
        mode = self.heatmap_mode
        if mode == "auto":
            if self.scan_of(subj) is not None and subj.extras is not None and subj.extras.scan_error_mm is not None:
                return "scan"
            if self.reference_vertices is not None:
                return "reference"
            return "silhouette"
        return mode

    def heatmap_values(self, subj: Subject | None = None) -> np.ndarray | None:
        subj = subj or self.subject
        if subj.shown is None:
            return None
        mode = self.effective_heatmap(subj)
        # Until a new body's extras arrive, the previous body's error map stands in.
        ex = subj.extras
        if mode == "reference" and self.reference_vertices is not None:
            return np.linalg.norm(subj.shown.prediction.vertices - self.reference_vertices, axis=1) * MM_PER_UNIT
        if mode == "scan" and ex is not None and ex.scan_error_mm is not None:
            return ex.scan_error_mm
        if mode == "silhouette" and ex is not None:
            return ex.silhouette_error_mm
        return None

    def _update_heatmap(self, subj: Subject, render: bool = True) -> None:
        mode = self.effective_heatmap(subj)
        values = None if mode == "off" else self.heatmap_values(subj)
        if values is None:
            self.body_view.set_heatmap(None)
        else:
            self.body_view.set_heatmap(values, HEATMAP_TITLES[mode], scale_key=subj.name)
        # A heatmap chosen with no reference, or no scan, is off: say why (once: this runs for every body).
        unmeasured = mode if ((mode == "reference" and self.reference_vertices is None)
                              or (mode == "scan" and self.scan is None)) else None
        if mode == "scan" and self.scan is not None and self.scan_of(subj) is None:
            unmeasured = "scan_other"
        if unmeasured is not None and unmeasured != self._heatmap_unmeasured:
            self.statusBar().showMessage(HEATMAP_UNMEASURED[unmeasured], 10000)
        self._heatmap_unmeasured = unmeasured
        if render:
            self.body_view.request_render(self._render_gap_ms())

    def set_heatmap_mode(self, mode: str) -> None:
        if mode not in HEATMAPS:
            return
        self.heatmap_mode = mode
        if self.heatmap_combo.currentText() != mode:
            self.heatmap_combo.setCurrentText(mode)
        self._update_heatmap(self.subject)

    # ============================================================ brush
    def _all_docs(self):
        for subj in self.subjects.values():
            yield from subj.docs.values()

    def set_radius(self, radius_px: float) -> None:
        for d in self._all_docs():
            d.radius_px = radius_px
        r = self.subject.docs["front"].radius_px
        if abs(self.radius_spin.value() - r) > 1e-6:
            self.radius_spin.blockSignals(True)
            self.radius_spin.setValue(r)
            self.radius_spin.blockSignals(False)
        for c in self.canvases.values():
            c.update()

    def scale_brush(self, factor: float) -> None:
        self.set_radius(self.subject.docs["front"].radius_px * factor)

    def set_tool(self, tool: str) -> None:
        for d in self._all_docs():
            d.tool = tool
        self.act["brush" if tool == "brush" else "eraser"].setChecked(True)

    def set_mirror(self, on: bool) -> None:
        for d in self._all_docs():
            d.mirror = on
        if self.act["mirror"].isChecked() != bool(on):
            self.act["mirror"].setChecked(bool(on))
        for c in self.canvases.values():
            c.update()

    def set_net(self, net: str) -> None:
        if net != self.net:
            if self.body_view.comparing:
                self.end_comparison()  # (its four bodies were made by the other net)
            self._settings_changed()
        self.net = net
        if self.net_combo.currentText() != net:
            self.net_combo.setCurrentText(net)
        self._request_all()

    def set_layout_choice(self, choice: str) -> None:
        """What the lateral masks show (``whole``, ``paper``), or ``auto``: read from each mask."""
        if choice != self.layout_choice:
            if self.body_view.comparing:
                self.end_comparison()  # (its four bodies read the lateral masks the other way)
            self._settings_changed()
        self.layout_choice = choice
        if self.layout_combo.currentText() != choice:
            self.layout_combo.setCurrentText(choice)
        self._request_all()

    def _toggle_canvas(self, **kw) -> None:
        for c in self.canvases.values():
            c.set_toggles(**kw)

    # ====================================================== edit actions
    def undo(self) -> None:
        history = self.subject.history
        if history.undo() is None:
            self.statusBar().showMessage("Finish the stroke to undo" if history.in_stroke else "Nothing to undo", 2000)
        self._controls_timer.start()

    def redo(self) -> None:
        history = self.subject.history
        if history.redo() is None:
            self.statusBar().showMessage("Finish the stroke to redo" if history.in_stroke else "Nothing to redo", 2000)
        self._controls_timer.start()

    def clear_view(self, view: str | None = None) -> None:
        self.document(view or self.current_view).clear()

    def fill_holes(self, view: str | None = None) -> None:
        """Fill the background the body encloses in one view (holes left while painting; one undo step)."""
        doc = self.document(view or self.current_view)
        if not doc.set_mask(fill_enclosed(doc.mask)):
            self.statusBar().showMessage(f"The {VIEW_TITLES[doc.view].lower()} mask has no holes to fill", 3000)

    def invert_view(self, view: str | None = None) -> None:
        """Swap body and background in one view (a mask loaded as a dark figure on white; one undo step)."""
        doc = self.document(view or self.current_view)
        doc.set_mask(~doc.mask)

    def clear_all(self) -> None:
        with self.subject.history.step():  # one undo brings both back
            for d in self.subject.docs.values():
                d.clear()

    def start_from_mean(self) -> None:
        if self.space_info is None:
            self.show_error("The body space is not loaded yet.", "Start from the mean body")
            return
        if self._model_mean_masks is None and "model" in self._jobs.values():
            # The side mask is drawn as the networks read one (their lateral layout): it follows once they
            # have loaded, unless this subject's masks change before.
            self._mean_pending = (self.active, self.subject.versions())
            self.statusBar().showMessage("Start from the mean body: it follows once the networks have loaded", 5000)
            return
        masks = dict(self._model_mean_masks or self.space_info.mean_masks)
        if self.layout_choice in self._mean_laterals:  # the "Side" box says another layout: its side mask
            masks["lateral"] = self._mean_laterals[self.layout_choice]
        with self.subject.history.step():
            for v in VIEWS:
                self.document(v).set_mask(masks[v])

    def _start_pending_mean(self) -> None:
        """The mean body asked for while the networks loaded, now that they have (or have failed to)."""
        if self._mean_pending is None:
            return
        if self._painting():  # (at the stroke's end, as masks that arrive: the stroke then changed them)
            self._after_stroke.append(self._start_pending_mean)
            return
        (name, versions), self._mean_pending = self._mean_pending, None
        if name == self.active and self.subject.versions() == versions:
            self.start_from_mean()
        else:
            self.statusBar().showMessage("Start from the mean body: not done, the masks changed meanwhile", 5000)

    def use_ghost(self) -> None:
        for v, c in self.canvases.items():
            if c.ghost is not None and self.document(v).is_empty:
                self.document(v).set_mask(c.ghost)
                return
        self.statusBar().showMessage("No ghost to use: draw one view, and the other shows the predicted one", 5000)

    def reload_networks(self) -> None:
        """Load the networks again (newer weights, or ones installed after a failed start), and the body space
        where it failed to load (without it no body is drawn)."""
        if "model" in self._jobs.values():
            return
        self.model_label.setText("Networks: loading…")
        if self.space is None and "space" not in self._jobs.values():
            self._jobs[self.worker.load_space(self.doc_shape)] = "space"
        self._jobs[self.worker.load_model(self.doc_shape)] = "model"

    # ======================================================== reference
    def pin_reference(self) -> None:
        shown = self.subject.shown
        if shown is None:
            self.show_error("Draw a body first: the current body becomes the reference.", "Pin reference")
            return
        self._set_reference_coeffs(shown.prediction.coeffs, shown.prediction.vertices)
        self._reference_unchecked = None  # (a body of this body space)
        self.statusBar().showMessage("Current body pinned as the reference", 4000)

    def _clear_reference(self) -> None:
        self._settings_changed()
        self.reference_coeffs = self.reference_vertices = None
        self._reference_unchecked = None
        self.body_view.set_reference(None)
        self._update_heatmap(self.subject)

    def _set_reference_coeffs(self, coeffs, vertices=None) -> None:
        self._settings_changed()
        self.reference_coeffs = np.asarray(coeffs, np.float32)
        if vertices is None and self.space is not None:
            vertices = self.space.to_vertices(self.reference_coeffs[: self.space.n_components])
        self.reference_vertices = None if vertices is None else np.asarray(vertices, np.float32)
        if self.reference_vertices is not None:
            self.body_view.set_reference(self.reference_vertices)
            self._update_heatmap(self.subject)

    # ============================================================ swap
    def swap(self, which: str = "lateral") -> None:
        if not self.model_ready:
            self.show_error("The networks are not loaded.", "Swap")
            return
        masks = {n: {v: (None if s.docs[v].is_empty else s.docs[v].snapshot()) for v in VIEWS}
                 for n, s in self.subjects.items()}
        self._swap_kind = which
        self._swap_versions = {n: s.versions() for n, s in self.subjects.items()}
        self._swap_settings = (self.net, self.layout_choice)  # (a swap made by another net is not shown)
        self._jobs[self.worker.swap(masks, self.net, self.layout_choice)] = "swap"
        self.statusBar().showMessage(f"Swapping {which} masks…", 3000)

    def _swap_is_current(self) -> bool:
        return (self._swap_versions == {n: s.versions() for n, s in self.subjects.items()}
                and self._swap_settings == (self.net, self.layout_choice))

    def _on_swap(self, job_id: int, result: dict) -> None:
        if not self._swap_is_current():
            self.statusBar().showMessage("Swap dropped: the masks or the net changed meanwhile; swap again", 6000)
            return
        # The originals first, then the exchanged bodies, each under the subject whose masks it keeps most
        # of: its frontal mask after a lateral swap, its lateral mask after a frontal one.
        order = (["A", "B", "A front + B lateral", "B front + A lateral"] if self._swap_kind == "lateral"
                 else ["A", "B", "B front + A lateral", "A front + B lateral"])
        self.swap_result = result
        # (labelled with the subject each exchanged body becomes if the swap is kept)
        # (a lateral swap's body becomes the subject of its frontal mask, a frontal swap's that of its lateral)
        owner = {k: k.split(" + ")[0 if self._swap_kind == "lateral" else 1][0] for k in order if "+" in k}
        labels = {k: k.replace(" + ", "\n+ ") + (f"\n(new {owner[k]})" if k in owner else "") for k in order}
        self.body_view.show_comparison([(labels[k], result[k].vertices) for k in order])
        self.subjects_panel.back.setEnabled(True)
        self.subjects_panel.keep.setEnabled(True)
        view = "lateral" if self._swap_kind == "lateral" else "frontal"
        self.subjects_panel.keep.setText(f"Keep: exchange the {view} masks")
        self.statusBar().showMessage("Swapped bodies side by side; paint or press 'Back to one body' to return", 8000)

    def end_comparison(self) -> None:
        self.body_view.end_comparison()
        self.subjects_panel.back.setEnabled(False)
        self.subjects_panel.keep.setEnabled(False)
        self.subjects_panel.keep.setText(KEEP_SWAP_TEXT)

    def keep_swap(self) -> None:
        """Make the shown swap real: exchange that view's masks between A and B (one undo step each)."""
        view = "lateral" if self._swap_kind == "lateral" else "front"
        if not self._swap_is_current():  # the bodies shown are of masks that are gone
            self.end_comparison()
            self.statusBar().showMessage("Not swapped: the masks or the net changed since the swap was shown; swap "
                                         "again", 6000)
            return
        a, b = self.subjects["A"].docs[view], self.subjects["B"].docs[view]
        mask_a, mask_b = a.snapshot(), b.snapshot()
        self.end_comparison()
        a.set_mask(mask_b)
        b.set_mask(mask_a)
        self.statusBar().showMessage(f"Swapped the {VIEW_TITLES[view].lower()} masks of A and B "
                                     "(Ctrl+Z undoes it, in subject A and in subject B)", 8000)

    # ============================================================ files
    def _ask_open(self, title: str, filters: str) -> str | None:
        self._end_strokes()
        path, _ = QFileDialog.getOpenFileName(self, title, "", filters)
        return path or None

    def _ask_save(self, title: str, filters: str, default: str = "", suffix: str = "") -> str | None:
        """A file name to write, asked for; ``suffix`` is added where the name has none (the dialog asked
        before replacing the file it was given, not that one: asked here, where it is there)."""
        self._end_strokes()
        path, _ = QFileDialog.getSaveFileName(self, title, default, filters)
        if path and suffix and not path.lower().endswith(suffix.lower()):
            path += suffix
            if Path(path).exists():
                answer = QMessageBox.question(self, title, f"{Path(path).name} already exists. Replace it?",
                                              QMessageBox.StandardButton.Yes | QMessageBox.StandardButton.No,
                                              QMessageBox.StandardButton.No)
                return path if answer == QMessageBox.StandardButton.Yes else None
        return path or None

    def _ask_folder(self, title: str) -> str | None:
        self._end_strokes()
        return QFileDialog.getExistingDirectory(self, title) or None

    def load_mask_image(self, view: str, path: str | None = None, subject: str | None = None) -> int | None:
        """Read a mask image (in the worker) into ``view`` of ``subject`` (default: the one shown)."""
        path = path or self._ask_open(f"Load {VIEW_TITLES[view].lower()} mask",
                                      "Images (" + " ".join(f"*{s}" for s in sorted(IMAGE_SUFFIXES)) + ")")
        if not path:
            return None
        job = self.worker.read_mask_image(path, self.doc_shape, view)
        self._jobs[job] = "mask_image"
        self._mask_target[job] = subject or self.active
        if self._mask_target[job] == self.active:
            self._set_current_view(view)  # (what the user then clears or inverts is most likely that mask)
        return job

    def _on_mask_image(self, job_id: int, result: dict) -> None:
        subject = self._mask_target.pop(job_id, self.active)
        doc = self.subjects[subject].docs[result["view"]]
        doc.set_mask(result["mask"])
        doc.note_source(_file_notes(result.get("repairs") or []))  # (framed into the canvas, the next repairs
        # no longer see the file's edges or size)
        self.subjects[subject].check_fit = True  # (a mirrored or swapped file is a common mistake: see _on_extras)
        steps = result.get("repairs") or []
        msg = f"Loaded {Path(result['path']).name} as the {VIEW_TITLES[result['view']].lower()} mask"
        if steps:
            msg += " (repaired: " + ", ".join(s["step"].replace("_", " ") for s in steps) + ")"
            msg += "".join(f". {s['note'].capitalize()}" for s in steps if s.get("note"))
        self.statusBar().showMessage(msg, 6000)

    def import_scan(self, path: str | None = None, subject: str | None = None) -> int | None:
        """Import a scan as ``subject``'s masks (default: the one shown). An import still running is stopped:
        the newest is the one that counts."""
        path = path or self._ask_open("Import a scan", "Meshes (*.obj *.ply *.stl *.off *.glb *.gltf)")
        if not path:
            return None
        if not self.model_ready:
            self.show_error("The networks are not loaded: a scan cannot be reconstructed yet.", "Import scan")
            return None
        subject = subject if subject in self.subjects else self.active
        self._stop_scan_import()
        note = ""
        if self._scan_frame_for is not None and str(path) != self._scan_frame_for:
            # (a unit, up axis or facing set for the last file, read into this one, made wrong masks unasked)
            was = self.scan_panel.reset_frame()
            if was:
                note = (f" (the Scan panel's {', '.join(was)} were for {Path(self._scan_frame_for).name}: back to "
                        "auto)")
        self._scan_frame_for = str(path)
        self.scan_path = str(path)
        self.scan_subject = subject
        job = self.worker.import_scan(path, self.doc_shape, self.layout_choice, self.scan_panel.frame())
        self._scan_job = job
        self._jobs[job] = "scan"
        self._mask_target[job] = subject  # its masks go to this subject, even if another is shown by then
        self.statusBar().showMessage(f"Importing {Path(path).name}…{note}")
        return job

    def _stop_scan_import(self) -> None:
        """Stop the scan import under way, if any (its result, should it come all the same, is dropped)."""
        job, self._scan_job = self._scan_job, None  # (first: a job that never ran says "cancelled" at once)
        if job is not None:
            self.worker.cancel(job)

    def _on_scan(self, job_id: int, result) -> None:
        if job_id != self._scan_job:  # (another import was asked for since, or the scan was removed)
            self._mask_target.pop(job_id, None)
            return
        self._scan_job = None
        self.scan = result.scan
        self.scan_name = Path(result.path).name
        self.body_view.set_scan(*result.display)  # decimated on the worker (a big scan would slow every frame)
        self._enable_scan_actions(True)
        self.scan_panel.show_scan(self.scan_name, len(self.scan.vertices), result.notices, result.repairs,
                                  self.scan.detected)
        subj = self.subjects[self._mask_target.pop(job_id, self.active)]
        self.scan_owner = subj.name
        height_cm = float(self.scan.height_m) * 100.0 if hasattr(self.scan, "height_m") else None
        if height_cm and MIN_HEIGHT_CM <= height_cm <= MAX_HEIGHT_CM:
            # Its subject's measurements and exports at the scanned person's stature (the other subject is
            # another person: its stature stays).
            was = subj.height_cm
            self.set_stature(subj, height_cm)
            if subj.height_cm != was:  # (the masks may come back the same: the stature alone is then unsaved)
                self._settings_changed()
        with subj.history.step():  # (one undo takes the scan's two masks back)
            for v in VIEWS:
                subj.docs[v].set_mask(resample_mask(result.masks[v], self.doc_shape))
                if v in result.repaired and subj.name == self.active:
                    self.canvases[v].set_repairs(*result.repaired[v])
        self.statusBar().showMessage(f"Imported {self.scan_name} as subject {subj.name}'s masks: fix them with the "
                                     "brush if needed", 8000)
        self._request_all()  # every body is fitted to the scan and measured at its stature (as remove_scan)

    def _on_scan_frame_changed(self) -> None:
        """The Scan panel's unit, up axis or facing was set: the scan imported last (loaded, or refused with
        the frame detected) is imported again with it; its masks replace the subject's (one undo away)."""
        if self.scan_path is not None:
            self.import_scan(self.scan_path, self.scan_subject)
        else:  # (set before a file is imported: for the next one)
            self._scan_frame_for = None

    def scan_of(self, subj: Subject):
        """The loaded scan where ``subj``'s masks came from it (its bodies are fitted onto it), else None: another
        subject's scan is no frame for these masks' body."""
        return self.scan if subj.name == self.scan_owner else None

    def remove_scan(self, refit: bool = True) -> None:
        self._stop_scan_import()
        self.scan_path = None
        self.scan_subject = self.scan_owner = None
        self.scan = None
        self.body_view.set_scan(None)
        self._enable_scan_actions(False)
        self.scan_panel.clear_scan()
        if refit:
            self._request_all()

    def _enable_scan_actions(self, scan: bool) -> None:
        """Show scan needs a scan; Overlap cannot be with one: the bodies are drawn fitted onto the scan, the
        pinned reference is not (the 3D view shows it only with bodies in the body space's frame)."""
        self.act["show_scan"].setEnabled(scan)
        overlap = self.act["overlap"]
        overlap.setEnabled(not scan)
        tip = OVERLAP_SCAN_TIP if scan else OVERLAP_TIP
        overlap.setToolTip(tip)
        overlap.setStatusTip(tip)

    def _on_export_requested(self, kind: str) -> None:
        self.export(kind)

    def export(self, kind: str, path: str | None = None) -> int | None:
        """Export the current body as OBJ, its skeleton as JSON, or the masks as PNG (``path``: a folder for masks)."""
        from shapemask_studio.core import export as ex
        from shapemask_studio.core.masks import mask_to_png_bytes

        subj = self.subject
        h = subj.height_cm
        if kind == "masks":
            if subj.docs["front"].is_empty and subj.docs["lateral"].is_empty:
                self.show_error("Nothing is drawn.", "Save masks")
                return None
            folder = path or self._ask_folder("Save the masks (front.png, lateral.png) in")
            if not folder:
                return None
            files = {Path(folder) / f"{v}.png": mask_to_png_bytes(d.snapshot())
                     for v, d in subj.docs.items() if not d.is_empty}
            # An empty view writes nothing: say so where the folder holds an older file of that view.
            stale = [f"{v}.png" for v, d in subj.docs.items() if d.is_empty and (Path(folder) / f"{v}.png").exists()]
            there = [p.name for p in files if p.exists()]
            if there and path is None:  # (a path given by a caller, e.g. a test, means "write there")
                buttons = QMessageBox.StandardButton.Yes | QMessageBox.StandardButton.No
                question = f"{' and '.join(there)} {'is' if len(there) == 1 else 'are'} already in {folder}. Replace?"
                self._end_strokes()
                if QMessageBox.question(self, "Save masks", question, buttons) != QMessageBox.StandardButton.Yes:
                    return None
        else:
            if subj.shown is None or self.space is None:
                self.show_error("There is no reconstructed body to export yet.", "Export")
                return None
            if not subj.body_is_current():
                why = f"the last prediction failed: {subj.error}" if subj.error else "its prediction is still running"
                self.show_error(f"The body shown is of earlier masks or settings ({why}). Export once it matches "
                                "them.", "Export")
                return None
            pred = subj.shown.prediction
            v, faces = pred.vertices.copy(), self.space.faces
            # A body shown over a scan is written as it is shown: fitted onto the scan, in the scan's frame and
            # units (as the CLI writes it), so that it overlays the scan in another program.
            scan = self.scan if subj.shown.frame == "scan" else None
            scan_name = self.scan_name
            y_up = self.export_panel.y_up.isChecked()  # (masks' bodies: one over a scan keeps the scan's frame)
            if scan is not None:
                from shapemask_studio.core.scan_import import place_on_scan, scan_frame_note

                def on_scan():
                    return tuple(scan.to_scan_frame(p) for p in place_on_scan(pred, scan))
            if kind == "obj":
                path = path or self._ask_save("Export the body as OBJ", "OBJ (*.obj)", f"body_{subj.name}.obj",
                                              ".obj")
                if not path:
                    return None
                header = f"ShapeMask Studio body, subject {subj.name}, net {pred.net}"
                if scan is not None:
                    header += "\n" + scan_frame_note(scan, scan_name)
                    files = {Path(path): lambda: ex.to_obj(on_scan()[0], faces, header=header)}
                else:
                    header += f", stature {h:.1f} cm\n{ex.frame_note(y_up)}"
                    files = {Path(path): lambda: ex.to_obj(ex.to_export_frame(v, h, y_up), faces, header=header)}
            elif kind == "measurements":
                ex_ok = subj.extras is not None and subj.extras_id == subj.shown_id
                values = subj.extras.measurements if ex_ok else None
                if values is None or not self._at_this_stature(subj, subj.extras.height_cm):
                    why = subj.extras.measure_error if ex_ok and subj.extras.measure_error else "they are being made"
                    self.show_error(f"This body's measurements are not there yet ({why}).", "Export measurements")
                    return None
                path = path or self._ask_save("Export the measurements as CSV", "CSV (*.csv)",
                                              f"measurements_{subj.name}.csv", ".csv")
                if not path:
                    return None
                source = f"ShapeMask Studio, subject {subj.name}, net {pred.net}, stature {h:g} cm"
                values = dict(values)
                files = {Path(path): lambda: ex.measurements_csv(values, source)}
            elif kind == "skeleton":
                if len(pred.joints) == 0:
                    self.show_error("This body space has no skeleton regressor.", "Export skeleton")
                    return None
                path = path or self._ask_save("Export the skeleton as JSON", "JSON (*.json)",
                                              f"skeleton_{subj.name}.json", ".json")
                if not path:
                    return None
                j, names, parents = pred.joints.copy(), self.space.joint_names, np.asarray(self.space.joint_parents)
                if scan is not None:
                    files = {Path(path): lambda: ex.scan_skeleton_json(on_scan()[1], names, parents, scan, scan_name)}
                else:
                    files = {Path(path): lambda: ex.skeleton_json(j, v, names, parents, h, y_up=y_up)}
            else:
                raise ValueError(kind)
        job = self.worker.export(files)
        self._jobs[job] = "export"
        if kind == "masks" and stale:
            self._stale_mask_files[job] = stale
        return job

    def _on_export(self, job_id: int, paths: list) -> None:
        stale = self._stale_mask_files.pop(job_id, [])
        note = (f" ({' and '.join(stale)} in that folder is older: its view is empty, so it was not written)"
                if stale else "")
        self.statusBar().showMessage("Wrote " + ", ".join(Path(p).name for p in paths) + note, 10000 if note else 6000)

    # ============================================================ refine
    def refine(self, auto: bool = False) -> None:
        """Refine the shown body to the drawn masks (the Refine button; ``auto``: "Refine when I pause")."""
        subj = self.subject
        if subj.shown is None or not self.model_ready:
            if not auto:
                self.show_error("There is no body to refine yet.", "Refine")
            return
        if self._refine_job is not None:
            if not auto and self._refine_masks[0] != subj.name:
                self.statusBar().showMessage(f"Subject {self._refine_masks[0]}'s body is being refined: refine "
                                             f"this one once it is done (or cancel it)", 5000)
            elif not auto:
                self.statusBar().showMessage("This body is being refined already", 3000)
            return
        if not subj.body_is_current():
            # The body shown is of older masks or settings (the prediction of the last stroke, or of another
            # net or layout, has not arrived, or it failed): refining it would fit those masks and show the
            # result as if it were of these, and the newer body would then be dropped as older than it.
            if not auto:
                self.statusBar().showMessage("The body is not up to date with the masks and settings yet: refine once it is",
                                             5000)
            return
        # The extras' prediction (with its own masks) if they are of the body shown, else the body's own.
        extras_ok = subj.extras is not None and subj.extras_id == subj.shown_id
        pred = subj.extras.prediction if extras_ok else subj.shown.prediction
        drawn = subj.drawn()
        req = LiveRequest(subj.name, drawn.get("front"), drawn.get("lateral"), net=self.net, height_cm=subj.height_cm,
                          scan=self.scan_of(subj), versions=subj.versions(), lateral_layout=self.layout_choice)
        self._refine_job = self.worker.refine(pred, req)
        self._refine_auto, self._refine_masks = auto, (subj.name, subj.versions())
        self._jobs[self._refine_job] = "refine"
        self.refine_panel.set_running(True)

    def _auto_refine(self) -> None:
        """The pause after a stroke's body: refine it, once per drawing, if the user still does not paint."""
        subj = self.subject
        if not self.refine_panel.auto.isChecked() or subj.shown is None or self._refine_job is not None:
            return
        if self._painting() or self._live_timer.isActive():
            return  # a stroke is under way: its end starts the timer again
        if not subj.body_is_current() or "refine" in subj.shown.prediction.repairs:
            return  # the body shown is not of these masks and settings yet, or it is their refinement already
        self.refine(auto=True)

    def cancel_refine(self) -> None:
        if self._refine_job is not None:
            self.worker.cancel(self._refine_job)

    def _on_refine(self, job_id: int, result: LiveResult) -> None:
        if job_id != self._refine_job:
            return
        self._refine_job = None
        self.refine_panel.set_running(False)
        rec = (result.prediction.repairs or {}).get("refine") or [{}]
        rec = rec[0] if isinstance(rec, list) and rec else rec
        stopped = isinstance(rec, dict) and rec.get("cancelled")
        self.refine_panel.set_progress(1.0, "stopped: kept the best so far" if stopped else "done")
        subj = self.subjects[result.key]
        if subj.versions() != result.versions or job_id < subj.shown_id:
            # The masks changed, or a body asked for after the refinement (another net, stature or scan)
            # is shown already: the refined body is of a state that is gone.
            what = "masks" if subj.versions() != result.versions else "body"
            self.refine_panel.set_progress(1.0, f"dropped: the {what} changed")
            if not self._refine_auto:
                self.statusBar().showMessage(f"Refinement dropped: the {what} changed meanwhile", 5000)
            return
        # Its id is newer than every prediction of these masks that was asked for before it;
        # its extras follow under the same id.
        subj.shown, subj.shown_id = result, job_id
        if subj.name == self.active:
            self._show_body(subj)
            self._update_status(subj)
        if isinstance(rec, dict) and "iou_before" in rec:
            # (here, not at the top: core.refine imports torch, seconds before the window could show)
            from shapemask_studio.core.refine import NOT_REFINED, kept_initial_reason, not_refined_reason

            def mean(x):
                return float(np.mean(list(x.values()))) if isinstance(x, dict) else float(x)

            if rec.get("stopped_early") in NOT_REFINED:
                self.refine_panel.set_progress(1.0, "not refined")
                self.statusBar().showMessage(f"Not refined: {not_refined_reason(rec)}", 8000)
                return
            ious = f"{mean(rec['iou_before']):.3f} -> {mean(rec['iou_after']):.3f}"
            why = kept_initial_reason(rec)
            if why:
                self.refine_panel.set_progress(1.0, "kept the network's body")
                self.statusBar().showMessage(f"Kept the network's body: {why} "
                                             f"(the refined candidate: silhouette IoU {ious})", 8000)
            else:
                how = f" (stopped after {rec.get('iterations', '?')} steps)" if stopped else ""
                self.statusBar().showMessage(f"Refined{how}: silhouette IoU {ious}", 8000)
        else:
            self.statusBar().showMessage("Refined to the silhouettes", 5000)

    # ======================================================== drag/drop
    def dragEnterEvent(self, event) -> None:  # noqa: N802 (Qt)
        if event.mimeData().hasUrls():
            event.acceptProposedAction()

    def dropEvent(self, event) -> None:  # noqa: N802 (Qt)
        paths = [u.toLocalFile() for u in event.mimeData().urls() if u.isLocalFile()]
        if paths:
            self._on_files_dropped(self.current_view, paths)
            event.acceptProposedAction()

    def _on_files_dropped(self, view: str, paths: list) -> None:
        images = [p for p in paths if Path(p).suffix.lower() in IMAGE_SUFFIXES]
        for p in paths:
            suffix = Path(p).suffix.lower()
            if suffix in MESH_SUFFIXES:
                self.import_scan(p)
            elif suffix == SESSION_SUFFIX:
                self.open_session(p, confirm=True)
            elif suffix not in IMAGE_SUFFIXES:
                self.show_error(f"Cannot open {Path(p).name}: drop a mask image, a mesh or a session file.",
                                "Drop")
        if len(images) == 2 and view is not None:
            # Two images at once: the frontal and the lateral, in name order.
            for v, p in zip(VIEWS, sorted(images)):
                self.load_mask_image(v, p)
        elif images:
            self.load_mask_image(view or "front", images[0])

    # ========================================================== closing
    def settled(self) -> bool:
        """Whether everything asked for has arrived (for --screenshot and tests)."""
        if _SHOWN_JOBS & set(self._jobs.values()):  # (a job done on the worker whose result is not yet shown)
            return False
        if self._after_stroke:  # (masks that wait for the stroke to end)
            return False
        if not self.model_ready and not self.model_error:
            return False
        if self.worker.busy() or self.body_view.render_pending or self._auto_refine_timer.isActive():
            return False
        if self.model_ready:
            subj = self.subject
            if subj.drawn() and not subj.error:
                if subj.shown is None or subj.shown_id < subj.latest_id:
                    return False
                if subj.extras_id != subj.shown_id or (subj.extras is None and not subj.extras_error):
                    return False
                if subj.extras is not None and not self._at_this_stature(subj, subj.extras.height_cm):
                    return False  # (measured again at the new stature)
        return True

    def grab_window(self) -> QImage:
        """The whole window as an image, with the 3D view's own rendering composed in
        (grabbing a VTK widget can give black under X servers without compositing)."""
        image = self.grab().toImage().convertToFormat(QImage.Format.Format_RGB32)
        shot = self.body_view.screenshot()
        target = self.body_view.plotter.interactor
        if shot is not None and shot.ndim == 3:
            rgb = np.ascontiguousarray(shot[..., :3], np.uint8)
            h, w = rgb.shape[:2]
            qimg = QImage(rgb.data, w, h, 3 * w, QImage.Format.Format_RGB888).copy()
            top_left = target.mapTo(self, QPoint(0, 0))
            p = QPainter(image)
            p.drawImage(QRectF(float(top_left.x()), float(top_left.y()), float(target.width()),
                               float(target.height())), qimg)
            p.end()
        return image

    def closeEvent(self, event) -> None:  # noqa: N802 (Qt)
        # A save or an export the user asked for may still wait behind a long write (a large export), and
        # shutting the worker down would drop it: write it here, now; if that fails, the window stays open.
        failed = []
        for job_id, kind, run in self.worker.take_waiting(("session_write", "export")):
            self._jobs.pop(job_id, None)
            what = "Save session" if kind == "session_write" else "Export"
            try:
                run()
                if kind == "session_write":
                    self._saved(job_id)
            except (ShapeMaskError, OSError) as exc:
                failed.append(f"{what}: {exc}")
            except Exception as exc:  # a bug: say so rather than close as if it were written
                traceback.print_exc()
                failed.append(f"{what}: {type(exc).__name__}: {exc}")
        if failed:
            event.ignore()
            self.show_error("Not written, so the window stays open to try again:\n" + "\n".join(failed))
            return
        if self.confirm_close_unsaved and not self._close_confirmed:
            at_risk = self.drawing_at_risk()
            if at_risk:
                event.ignore()
                self._ask_close_unsaved(at_risk)
                return
        self._closing = True
        self._live_timer.stop()
        for d in self._all_docs():
            if d.in_stroke:
                d.commit_stroke()
        # An autosave handed to the worker may still wait behind a long write, and shutting the worker
        # down drops it: stop the worker first, then write the current state here.
        if "autosave" in self._jobs.values():
            self._autosave_dirty = True
        self.hide()  # a long job (a scan import) stops at its next stage, up to seconds: not with a frozen window
        self.worker.shutdown()
        self.close_autosave()
        if self._autosave_lock is not None:
            self._autosave_lock.unlock()
        self.body_view.close_plotter()
        for b in list(self._boxes):
            b.close()
        super().closeEvent(event)


def install_excepthook(window: MainWindow) -> None:
    """Unexpected exceptions in Qt callbacks: print them, tell the user, keep the app and the drawing."""
    def hook(exc_type, exc, tb):
        traceback.print_exception(exc_type, exc, tb)
        try:
            window.show_error(f"Unexpected error: {exc_type.__name__}: {exc}\nYour drawing is kept.")
        except Exception:  # the window may be gone
            pass
    sys.excepthook = hook
