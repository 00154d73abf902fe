"""All slow work of the app, off the GUI thread: model load, inference, scan import, refinement, export.

One :class:`Worker` (a QObject living in the GUI thread) runs jobs on three
background lanes and reports back through Qt signals, which Qt queues to the
GUI thread:

- the *live* lane runs predictions. Only the latest request per subject runs
  (a newer one replaces a pending one), so painting never queues work up;
  results carry the request id, and the window drops any that is older than
  what it shows. A stroke changes one view, so each subject keeps a
  :class:`~shapemask_studio.core.inference.ViewCache` and only the changed
  view is prepared and run. A stroke's end (a *final* request) stops a drag's
  prediction that is still running. A prediction's extras (own masks,
  overlays, error maps, measurements) wait until the window has drawn its body
  (:meth:`Worker.body_drawn`, at most ``EXTRAS_WAIT_S``), so that they do not
  share the two cores with the 3D render.
- the *jobs* lane runs everything else in order: loading the body space and
  the networks, importing a scan, refining, swapping, reading mask images.
  Jobs can report progress and be cancelled.
- the *files* lane writes files (sessions, autosaves, exports), so that saving
  the user's work never waits behind a scan import, and reads sessions, in
  order with those writes (an Open right after a Save reads what was saved).

Job functions take plain data (numpy arrays, paths, core objects) and return
plain data; they never touch a widget or VTK.
"""

from __future__ import annotations

import functools
import os
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from PySide6.QtCore import QObject, Signal

from shapemask_studio.core.errors import Cancelled, ShapeMaskError

LOADER_JOIN_S = 60.0  #: how long closing waits for the other layouts' weights to finish loading
#: the lanes: strokes' predictions; long jobs (loading the networks, scans, masks, sessions, refinement, swap);
#: writing files (sessions, autosaves, exports), which the user's work must not wait behind a scan import for
LIVE, JOBS, FILES = "live", "jobs", "files"
LANE_NICENESS = 5  #: the lanes' threads run this much nicer than the GUI thread, so the brush comes first
#: a prediction's extras wait (at most this long) until the window has drawn its body, so that the
#: 3D render (software GL, both cores) does not share the CPU with them
EXTRAS_WAIT_S = 0.25


def torch_threads() -> int:
    """Intra-op threads for the lanes' torch work (``$SHAPEMASK_TORCH_THREADS``, default 1)."""
    return max(1, int(os.environ.get("SHAPEMASK_TORCH_THREADS", "1")))


def _single_threaded_libraries() -> None:
    """The lanes' numerical libraries run on the calling thread only.

    The app's work items are small (a 256 px mask, a batch of one); library
    thread pools (OpenCV's, OpenMP's) then cost more in hand-offs than they
    save, and on two cores their helper threads take the core the GUI thread
    needs (measured: an OpenCV pool thread used ~12 ms of CPU per prediction).
    """
    import cv2
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(torch_threads())  # OpenMP's thread count is per calling thread


def _lower_thread_priority(increment: int) -> None:
    """Make the calling thread nicer (Linux schedules threads by their own nice value); no-op elsewhere."""
    if not hasattr(os, "setpriority") or not hasattr(threading, "get_native_id"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + increment))
    except OSError:
        pass


# ----------------------------------------------------------------- results
@dataclass
class LiveResult:
    """A prediction, ready to show.

    Attributes
    ----------
    key : the subject it is for
    prediction : core.inference.Prediction (without its own masks: see :class:`Extras`)
    display_vertices : (N, 3) float32, what the 3D view shows: normalized, or fitted to the scan (metres)
    frame : "normalized" or "scan"
    worker_ms : time the worker spent on it
    normals : (N, 3) float32 vertex normals of ``display_vertices`` (computed here, not on the GUI thread)
    display_joints : (J, 3) float32, the skeleton's joints placed as ``display_vertices`` are
    """

    key: str
    prediction: Any
    display_vertices: np.ndarray
    frame: str
    worker_ms: float
    versions: tuple = ()
    normals: np.ndarray | None = None
    display_joints: np.ndarray | None = None


def _placed(pred, scan) -> tuple[np.ndarray, np.ndarray, str]:
    """What the 3D view draws of a prediction: (vertices, joints, frame): normalized, or fitted onto the scan."""
    if scan is None:
        return pred.vertices, pred.joints, "normalized"
    from shapemask_studio.core.scan_import import place_on_scan

    vertices, joints = place_on_scan(pred, scan)
    return vertices.astype(np.float32), joints.astype(np.float32), "scan"


@dataclass
class Extras:
    """What follows a prediction: its own masks, canvas overlays, error maps, measurements.

    Attributes
    ----------
    prediction : the same Prediction, with ``masks`` and ``iou`` filled
    overlays : {view: overlays.ViewOverlay}
    silhouette_error_mm : (N,) float32, vs the drawn masks
    scan_error_mm : (N,) float32 distance to the scan, or None
    measurements : {name: cm} or None; measure_error says why when None
    height_cm : the stature the measurements are scaled to
    """

    key: str
    prediction: Any
    overlays: dict
    silhouette_error_mm: np.ndarray
    scan_error_mm: np.ndarray | None = None
    measurements: dict | None = None
    measure_error: str | None = None
    worker_ms: float = 0.0
    height_cm: float = 170.0


@dataclass
class LiveRequest:
    """Masks to predict from. ``front``/``lateral`` are (H, W) bool document masks, None when not drawn."""

    key: str
    front: np.ndarray | None
    lateral: np.ndarray | None
    net: str = "auto"
    height_cm: float = 170.0
    scan: Any = None
    lateral_layout: str = "auto"  # what the lateral mask shows, or "auto": read from it (Predictor.predict)
    versions: tuple = ()
    extras: bool = True


@dataclass
class JobContext:
    """Handed to each job: progress reporting and cancellation."""

    job_id: int
    worker: "Worker"
    cancelled: threading.Event = field(default_factory=threading.Event)

    def should_stop(self) -> bool:
        return self.cancelled.is_set() or self.worker._stopping.is_set()

    def progress(self, fraction: float, message: str = "") -> None:
        self.worker.progress.emit(self.job_id, float(fraction), str(message))

    def newer_pending(self, key: str) -> bool:
        """Whether a newer request for ``key`` waits (then optional work is skipped)."""
        return self.worker._has_pending(LIVE, key)

    def final_pending(self, key: str) -> bool:
        """Whether a newer request for ``key`` that is not a drag's waits (a stroke's end, an undo...).

        A prediction then stops: its body would be superseded at once. (Drag requests
        do not stop one another: on a slow machine every drag body would be stopped
        by the next, and the body would not move until the stroke ended.)
        """
        return self.worker._has_pending(LIVE, key, final=True)


@dataclass
class _Job:
    job_id: int
    kind: str
    fn: Callable
    args: tuple
    lane: str
    key: str | None = None
    ctx: JobContext | None = None
    final: bool = True  #: False for a drag's live request (see JobContext.final_pending)


class _Lane:
    def __init__(self, name: str, worker: "Worker"):
        self.name = name
        self.worker = worker
        self.queue: deque[_Job] = deque()
        self.current: _Job | None = None
        self.thread = threading.Thread(target=self._run, name=f"shapemask-{name}", daemon=True)

    def _run(self) -> None:
        w = self.worker
        _lower_thread_priority(LANE_NICENESS)
        _single_threaded_libraries()
        while True:
            with w._cond:
                while not self.queue and not w._stopping.is_set():
                    w._cond.wait()
                if w._stopping.is_set():
                    return
                job = self.queue.popleft()
                self.current = job
            try:
                w._run_job(job)
            finally:
                with w._cond:
                    self.current = None
                    w._cond.notify_all()


# ------------------------------------------------------------------ worker
class Worker(QObject):
    """The app's one worker.

    Parameters
    ----------
    predictor_loader : () -> core.inference.Predictor (default ``Predictor.load(freeze=True)``)
    space_loader : () -> core.body_space.BodySpace (default ``BodySpace.load``)

    Signals
    -------
    finished(job_id, kind, result) : a job's result (kinds below)
    failed(job_id, kind, message) : a job raised; the message is for the user
    progress(job_id, fraction, message)

    Kinds: "space" (:class:`SpaceInfo`), "model" (dict info), "prediction"
    (:class:`LiveResult`), "extras" (:class:`Extras`), "mask_image",
    "scan" (:class:`ScanResult`), "refine" (Prediction), "swap" (dict),
    "export" (list of paths), "session_read" (SessionState), "session_write".
    """

    finished = Signal(int, str, object)
    failed = Signal(int, str, str)
    progress = Signal(int, float, str)

    def __init__(self, predictor_loader: Callable | None = None, space_loader: Callable | None = None,
                 parent: QObject | None = None):
        super().__init__(parent)
        # The lanes run Python between the native calls that release the GIL;
        # a short switch interval hands it back to the GUI thread quickly.
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.001))
        self._predictor_loader = predictor_loader
        self._space_loader = space_loader
        self.predictor = None  # set on the jobs lane once loaded; read by the live lane
        self.space = None
        self._normals = None
        self._loaders: list[threading.Thread] = []  # the other layouts' weights loading beside the first strokes
        self._smoother = None
        self._view_caches: dict = {}  # subject key -> core.inference.ViewCache (live lane only)
        self._drawn_id = 0  # the newest prediction job whose body the window has drawn (or will not draw)
        self._cond = threading.Condition()
        self._stopping = threading.Event()
        #: set by the window while a stroke is being drawn: the second core is then the brush's (_job_predict)
        self.brush_down = threading.Event()
        self._next_id = 1
        self._lanes = {name: _Lane(name, self) for name in (LIVE, JOBS, FILES)}
        for lane in self._lanes.values():
            lane.thread.start()

    # ------------------------------------------------------------ plumbing
    def _submit(self, kind: str, fn: Callable, *args, lane: str = JOBS, key: str | None = None,
                final: bool = True) -> int:
        with self._cond:
            if self._stopping.is_set():
                return 0
            job_id = self._next_id
            self._next_id += 1
            job = _Job(job_id, kind, fn, args, lane, key, final=final)
            job.ctx = JobContext(job_id, self)
            q = self._lanes[lane].queue
            if key is not None:
                # The latest request wins: drop pending ones for the same key.
                for old in [j for j in q if j.key == key]:
                    q.remove(old)
            q.append(job)
            self._cond.notify_all()
        return job_id

    def _has_pending(self, lane: str, key: str, final: bool = False) -> bool:
        with self._cond:
            return any(j.key == key and (not final or j.final) for j in self._lanes[lane].queue)

    def body_drawn(self, job_id: int) -> None:
        """The window has drawn prediction ``job_id``'s body, or will not draw it (stale, another subject)."""
        with self._cond:
            if job_id > self._drawn_id:
                self._drawn_id = job_id
                self._cond.notify_all()

    def _wait_drawn(self, ctx: JobContext, key: str, timeout_s: float) -> None:
        """Until the window has drawn ``ctx``'s body, a newer request for ``key`` waits, or ``timeout_s``."""
        with self._cond:
            self._cond.wait_for(lambda: self._drawn_id >= ctx.job_id or ctx.should_stop()
                                or self._has_pending(LIVE, key), timeout_s)

    def view_cache(self, key: str):
        """The live lane's :class:`~shapemask_studio.core.inference.ViewCache` for a subject."""
        from shapemask_studio.core.inference import ViewCache

        return self._view_caches.setdefault(key, ViewCache())

    def _run_job(self, job: _Job) -> None:
        try:
            result = job.fn(job.ctx, *job.args)
        except ShapeMaskError as exc:
            self._emit_failed(job, str(exc))
        except Exception as exc:  # a bug or an unexpected library error: report, keep running
            traceback.print_exc()
            self._emit_failed(job, f"unexpected error in {job.kind}: {type(exc).__name__}: {exc}")
        else:
            if job.ctx.cancelled.is_set() and job.kind != "prediction":
                self._emit_failed(job, "cancelled")
            elif result is not None and not self._stopping.is_set():
                self.finished.emit(job.job_id, job.kind, result)

    def _emit_failed(self, job: _Job, message: str) -> None:
        if not self._stopping.is_set():
            self.failed.emit(job.job_id, job.kind, message)

    def emit_result(self, ctx: JobContext, kind: str, result) -> None:
        """For jobs that deliver more than one result (a prediction, then its extras)."""
        if not self._stopping.is_set():
            self.finished.emit(ctx.job_id, kind, result)

    def normals(self, vertices: np.ndarray) -> np.ndarray | None:
        """Vertex normals in the body space's topology (None before it is loaded)."""
        from shapemask_studio.app.overlays import VertexNormals

        if self.space is None:
            return None
        if self._normals is None:
            self._normals = VertexNormals(self.space.faces, self.space.n_vertices)
        return self._normals(vertices)

    def smoother(self):
        """Neighbour averaging in the body space's topology (None before it is loaded)."""
        from shapemask_studio.app.overlays import VertexSmoother

        if self.space is None:
            return None
        if self._smoother is None:
            self._smoother = VertexSmoother(self.space.faces, self.space.n_vertices)
        return self._smoother

    def cancel(self, job_id: int) -> bool:
        """Cancel a pending or running job; returns whether it was found."""
        with self._cond:
            for lane in self._lanes.values():
                for j in list(lane.queue):
                    if j.job_id == job_id:
                        lane.queue.remove(j)
                        self._cond.notify_all()
                        break
                else:
                    if lane.current is not None and lane.current.job_id == job_id:
                        lane.current.ctx.cancelled.set()  # the job sees it and reports "cancelled"
                        return True
                    continue
                break
            else:
                return False
        self._emit_failed(j, "cancelled")  # it never ran: say so, as a running job would
        return True

    def busy(self, lane: str | None = None) -> bool:
        with self._cond:
            lanes = [self._lanes[lane]] if lane else self._lanes.values()
            return any(ln.queue or ln.current is not None for ln in lanes)

    def wait_idle(self, timeout_s: float = 10.0) -> bool:
        """Block until both lanes are idle (for tests and shutdown); returns whether they became idle."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while any(ln.queue or ln.current is not None for ln in self._lanes.values()):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def take_waiting(self, kinds: tuple[str, ...]) -> list[tuple[int, str, Callable[[], Any]]]:
        """Take the jobs of these kinds that wait (not the one running) off the queues, oldest first, to run
        them elsewhere: ``(job id, kind, run)``; ``run()`` does the job's work and returns its result. For
        the saves and exports the user asked for, which :meth:`shutdown` would drop, when the window closes."""
        with self._cond:
            taken = []
            for lane in self._lanes.values():
                for job in [j for j in lane.queue if j.kind in kinds]:
                    lane.queue.remove(job)
                    taken.append(job)
        return [(j.job_id, j.kind, functools.partial(j.fn, j.ctx, *j.args))
                for j in sorted(taken, key=lambda j: j.job_id)]

    def shutdown(self, timeout_s: float = 5.0) -> None:
        """Stop the lanes: cancel what runs, drop what waits. Lane threads are daemons, so a stuck job cannot
        hang exit. The other layouts' weights, loading, are waited for (a second or two): a daemon thread still
        inside torch when the interpreter ends takes the process down (std::terminate, exit code 134)."""
        with self._cond:
            self._stopping.set()
            for lane in self._lanes.values():
                lane.queue.clear()
                if lane.current is not None:
                    lane.current.ctx.cancelled.set()
            self._cond.notify_all()
        for lane in self._lanes.values():
            lane.thread.join(timeout_s)
        for thread in self._loaders:
            thread.join(LOADER_JOIN_S)

    # ------------------------------------------------------------ requests
    @property
    def next_id(self) -> int:
        """The id the next request will get (every result older than it is from before now)."""
        with self._cond:
            return self._next_id

    def load_space(self, doc_shape: tuple[int, int]) -> int:
        return self._submit("space", _job_load_space, self._space_loader, tuple(doc_shape))

    def load_model(self, doc_shape: tuple[int, int] | None = None) -> int:
        """Load the networks; with ``doc_shape``, the result also holds the mean body's masks as these
        networks' weights draw them (their lateral layout), at the document's resolution."""
        return self._submit("model", _job_load_model, self._predictor_loader, doc_shape)

    def predict(self, request: LiveRequest) -> int:
        return self._submit("prediction", _job_predict, request, lane=LIVE, key=request.key, final=request.extras)

    def measure(self, key: str, for_id: int, vertices: np.ndarray, height_cm: float) -> int:
        """Measure a body shown already at another stature; delivers "measurements" (a dict: ``key``,
        ``for_id``, ``height_cm``, ``measurements``, ``measure_error``). The latest request per subject wins."""
        return self._submit("measurements", _job_measure, key, int(for_id), vertices, float(height_cm), lane=LIVE,
                            key=f"{key}\0measure")

    def read_mask_image(self, path: str, doc_shape: tuple[int, int], view: str) -> int:
        return self._submit("mask_image", _job_read_mask_image, os.fspath(path), doc_shape, view)

    def import_scan(self, path: str, doc_shape: tuple[int, int] = (256, 256), lateral_layout: str = "auto",
                    frame: dict | None = None) -> int:
        """``lateral_layout``: the layout to draw the scan's lateral mask in (``auto``: the networks' own);
        ``frame``: the scan's ``unit``, ``up`` and ``facing`` where they are given (None: detected)."""
        return self._submit("scan", _job_import_scan, os.fspath(path), tuple(doc_shape), lateral_layout,
                            dict(frame or {}))

    def refine(self, prediction, request: LiveRequest, iterations: int = 60) -> int:
        """Refine ``prediction`` (made from ``request``'s masks); delivers "refine", then its "extras"."""
        return self._submit("refine", _job_refine, prediction, request, int(iterations))

    def fit_hint(self, key: str, prediction, versions: tuple) -> int:
        """Look into a body that matches its masks poorly (``Predictor.better_reading``); delivers "fit_hint"
        (a dict: ``key``, ``versions``, ``hint``: what, undone, makes it match, or "")."""
        return self._submit("fit_hint", _job_fit_hint, key, prediction, versions, key=f"{key}\0fit_hint")

    def swap(self, masks: dict, net: str = "auto", lateral_layout: str = "auto") -> int:
        return self._submit("swap", _job_swap, masks, net, lateral_layout)

    def export(self, files: dict) -> int:
        """``files``: {path: payload builder () -> str | bytes}; all written atomically together."""
        return self._submit("export", _job_export, files, lane=FILES)

    def read_session(self, path: str, doc_shape: tuple[int, int] | None = None) -> int:
        """``doc_shape``: the masks are resampled to it here (a session's masks may be up to 4096 px)."""
        # (on the files lane, after the writes asked for before it: an Open right after a Save reads what was saved)
        return self._submit("session_read", _job_read_session, os.fspath(path), doc_shape, lane=FILES)

    def write_session(self, path: str, data: bytes, kind: str = "session_write") -> int:
        return self._submit(kind, _job_write_bytes, os.fspath(path), data, lane=FILES,
                            key=("autosave" if kind == "autosave" else None))


# -------------------------------------------------------------------- jobs
@dataclass
class SpaceInfo:
    """The body space and the mean body's masks (for "start from the mean body" when no networks have
    loaded: drawn in the paper's lateral layout; the model job draws them as its weights read them)."""

    space: Any
    mean_masks: dict
    #: the body space's own digest (its mean body and basis): what a session's pinned reference coefficients mean
    fingerprint: str = ""


def space_fingerprint(space) -> str:
    """A digest of what a body space's coefficients mean (its mean body and its basis), for a session's
    reference: the same coefficients in another body space are another body."""
    import hashlib

    h = hashlib.sha256()
    for a in (space.mean, space.basis):
        h.update(np.ascontiguousarray(a, np.float32).tobytes())
    return h.hexdigest()[:16]


@dataclass
class ScanResult:
    """An imported scan: the mesh, its extracted and repaired masks, and what was repaired."""

    path: str
    scan: Any
    masks: dict  # {view: float framed coverage at the canvas's size}
    repairs: dict  # {view: [step dicts]}
    notices: list
    repaired: dict = field(default_factory=dict)  # {view: ((H, W) bool added, (H, W) bool removed)} at doc size
    display: tuple | None = None  # (vertices, faces) the 3D view draws: the scan, decimated past SCAN_DISPLAY_FACES


#: the 3D view draws a scan with at most about this many triangles (a decimated copy, made on the worker: a
#: scan of millions of faces drawn translucent in every frame would slow the brush); masks and distances use all.
#: (Under a software GL a render with a scan of 100 000 took ~5 times the body's alone; at 30 000, some 3 times.
#: Drawn translucent round the body, the scan needs no finer.)
SCAN_DISPLAY_FACES = 30_000


def scan_display_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(vertices float32, faces int64) of a scan as the 3D view draws it: decimated past SCAN_DISPLAY_FACES."""
    from shapemask_studio.core.scan_import import cluster_decimate

    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    if len(f) > SCAN_DISPLAY_FACES:
        v, f = cluster_decimate(v, f, SCAN_DISPLAY_FACES)
    return v.astype(np.float32), f


def _job_load_space(ctx: JobContext, loader, doc_shape) -> SpaceInfo:
    from shapemask_studio.app.document import resample_mask
    from shapemask_studio.core.body_space import BodySpace
    from shapemask_studio.core.masks import MaskRenderer

    space = loader() if loader else BodySpace.load()
    renderer = MaskRenderer(space.faces, space.parts)
    # Framed at the document's resolution (not the network's 128 px) for crisp edges.
    front, lateral = renderer.masks(space.mean, out_px=int(max(doc_shape)))
    ctx.worker.space = space
    ctx.worker.normals(space.mean)  # compiles (or loads) the normals kernel before the first body
    masks = {"front": resample_mask(front, doc_shape), "lateral": resample_mask(lateral, doc_shape)}
    return SpaceInfo(space, masks, space_fingerprint(space))


def _job_load_model(ctx: JobContext, loader, doc_shape=None) -> dict:
    from shapemask_studio.core.inference import Predictor

    # The lane's torch thread count is set where the lane starts (_single_threaded_libraries).
    t0 = time.perf_counter()
    # Long-lived: frozen graphs pay off. Two threads where there are two cores (Predictor.parallel_views'
    # default), but not for a drag's bodies: see _job_predict.
    predictor = loader() if loader else Predictor.load(freeze=True)
    load_ms = (time.perf_counter() - t0) * 1e3
    # The mean body's masks as these weights read a lateral mask ("start from the mean body"), at the
    # document's resolution where it is given.
    out = {"info": dict(predictor.info), "load_ms": load_ms, "predictor": predictor}
    if doc_shape is not None:
        from shapemask_studio.app.document import resample_mask

        px = int(max(doc_shape))
        mean = predictor.renderer.masks(predictor.space.mean, out_px=px)
        out["mean_masks"] = {v: resample_mask(m, doc_shape) for v, m in zip(("front", "lateral"), mean)}
        front, lateral = out["mean_masks"]["front"], out["mean_masks"]["lateral"]
        # the mean body's side mask in each other layout whose weights are there (the "Side" box says one)
        out["mean_laterals"] = {lay: resample_mask(predictor.renderer_for(lay).view_mask(predictor.space.mean,
                                                                                        "lateral", out_px=px),
                                                   doc_shape)
                                for lay in getattr(predictor, "layout_sets", {})}
    else:
        front, lateral = (m > 0.5 for m in predictor.renderer.masks(predictor.space.mean))
    # Warm up (numba kernels, torch's first call: all three nets' layers) so that the first stroke is fast.
    predictor.predict(front=front, lateral=lateral)
    ctx.worker.predictor = predictor
    # The other lateral layouts' weights load on their first mask (Predictor.for_layout): load them now, beside
    # the first strokes, so that a side mask drawn without the arms does not wait for them.
    for layout in getattr(predictor, "layout_sets", {}):
        # (not a daemon: see Worker.shutdown)
        loader = threading.Thread(target=_load_layout, args=(predictor, layout), name="shapemask-layouts")
        ctx.worker._loaders.append(loader)
        loader.start()
    return out


def _load_layout(predictor, layout: str) -> None:
    _single_threaded_libraries()  # (as the lanes: beside the brush, on two cores)
    try:
        predictor.for_layout(layout)
    except ShapeMaskError:  # (said where that layout's first mask asks for it: as the body's error)
        pass


def _require_predictor(ctx: JobContext):
    p = ctx.worker.predictor
    if p is None:
        raise ShapeMaskError("the networks are not loaded (see the status bar); painting still works")
    return p


def _job_predict(ctx: JobContext, req: LiveRequest):
    predictor = _require_predictor(ctx)
    t0 = time.perf_counter()
    # A stroke changes one view: the other view's input and descriptor come from the subject's cache.
    # A newer final request (the stroke's end) stops it: its body would be superseded at once.
    # While a stroke is drawn (a drag's request, or the next stroke has begun) the second core is the
    # brush's: one thread. Otherwise the window waits for the body, and a frontal mask's two readings (the
    # mask and its mirror image) run side by side where the predictor may use two threads.
    one_thread = not req.extras or ctx.worker.brush_down.is_set()
    pred = predictor.predict(front=req.front, lateral=req.lateral, net=req.net, render=False,
                             cache=ctx.worker.view_cache(req.key), should_stop=lambda: ctx.final_pending(req.key),
                             parallel=False if one_thread else None, lateral_layout=req.lateral_layout)
    if pred is None:
        return None
    display, joints, frame = _placed(pred, req.scan)
    if ctx.final_pending(req.key):
        return None
    normals = ctx.worker.normals(display)
    ctx.worker.emit_result(ctx, "prediction", LiveResult(req.key, pred, display, frame,
                                                         (time.perf_counter() - t0) * 1e3, req.versions, normals,
                                                         joints))
    if not req.extras or ctx.newer_pending(req.key) or ctx.should_stop():
        return None
    ctx.worker._wait_drawn(ctx, req.key, EXTRAS_WAIT_S)
    if ctx.newer_pending(req.key) or ctx.should_stop():
        return None
    try:
        extras = _extras(predictor, req, pred, display, ctx.worker.smoother())
    except Exception as exc:  # the body stands: what follows it (overlays, error maps, measurements) failed
        if not isinstance(exc, ShapeMaskError):
            traceback.print_exc()
        message = str(exc) if isinstance(exc, ShapeMaskError) else f"{type(exc).__name__}: {exc}"
        ctx.worker.emit_result(ctx, "extras_failed", {"key": req.key, "message": message})
        return None
    ctx.worker.emit_result(ctx, "extras", extras)
    return None


def _extras(predictor, req: LiveRequest, pred, display: np.ndarray, smoother=None) -> Extras:
    """Everything that follows a body: its own masks, the canvases' overlays, error maps, measurements."""
    from shapemask_studio.app.overlays import silhouette_error_mm, view_overlays

    t1 = time.perf_counter()
    # The body's own lateral mask is drawn in the layout its lateral mask was read in; with none drawn, in the one
    # the "Side" box names (its ghost is what "Use ghost" puts in as the side mask). (One thread: these run once
    # the body is shown, when the brush may be drawing again.)
    layout = pred.lateral_layout or (req.lateral_layout if req.lateral_layout != "auto" else None)
    full = predictor.from_coeffs(pred.coeffs, pred.net, render=True, inputs=pred.inputs, parallel=False,
                                 lateral_layout=layout)
    full.repairs = pred.repairs
    full.timings_ms = {**pred.timings_ms, **{f"extras_{k}": v for k, v in full.timings_ms.items()}}
    lateral_vertices = predictor.renderer_for(layout).used_lateral
    drawn = {}
    for view, m in (("front", req.front), ("lateral", req.lateral)):
        if m is not None:
            drawn[view] = predictor.prepare(m, view)[2]  # the cleaned mask, framed as the network saw it
    shapes = {"front": (req.front if req.front is not None else req.lateral).shape}
    shapes["lateral"] = (req.lateral if req.lateral is not None else req.front).shape
    extras = Extras(
        key=req.key,
        prediction=full,
        overlays=view_overlays(full, drawn, shapes, lateral_vertices),
        silhouette_error_mm=silhouette_error_mm(full.vertices, full.masks, full.inputs, lateral_vertices, smoother),
    )
    if req.scan is not None:
        from shapemask_studio.core.scan_import import distance_to_scan

        extras.scan_error_mm = np.asarray(distance_to_scan(display, req.scan), np.float32)
    extras.height_cm = float(req.height_cm)
    extras.measurements, extras.measure_error = _measurements(predictor, full.vertices, req.height_cm)
    extras.worker_ms = (time.perf_counter() - t1) * 1e3
    return extras


def _measurements(predictor, vertices: np.ndarray, height_cm: float) -> tuple[dict | None, str | None]:
    """(measurements, None), or (None, why) where the body cannot be measured."""
    from shapemask_studio.core.measure import measure

    try:
        return measure(vertices, predictor.space, height_cm=height_cm), None
    except ShapeMaskError as exc:
        return None, str(exc)


def _job_measure(ctx: JobContext, key: str, for_id: int, vertices: np.ndarray, height_cm: float) -> dict:
    measurements, error = _measurements(_require_predictor(ctx), vertices, height_cm)
    return {"key": key, "for_id": for_id, "height_cm": height_cm, "measurements": measurements,
            "measure_error": error}


def _job_fit_hint(ctx: JobContext, key: str, prediction, versions: tuple) -> dict:
    better = _require_predictor(ctx).better_reading(prediction)
    hint = "" if better is None else (f"it seems {better[0]} (undone, the body matches the masks at IoU "
                                      f"{better[1]:.2f})")
    return {"key": key, "versions": versions, "hint": hint}


def _job_read_mask_image(ctx: JobContext, path: str, doc_shape, view: str) -> dict:
    from shapemask_studio.core.masks import clean_mask, frame_mask, photo_hint, read_mask_image

    from shapemask_studio.app.document import resample_mask

    mask = read_mask_image(path)  # (its errors name the file)
    try:
        cleaned, report = clean_mask(mask, view=view)
    except ShapeMaskError as exc:  # (an all-black image: "front mask is empty" said nothing of which file)
        raise ShapeMaskError(f"{os.path.basename(path)}: {exc}{photo_hint(path)}") from exc
    framed = frame_mask(cleaned, out_px=int(doc_shape[0])) if doc_shape[0] == doc_shape[1] else frame_mask(cleaned)
    return {"path": path, "view": view, "mask": resample_mask(framed, doc_shape), "repairs": report.steps}


def _job_import_scan(ctx: JobContext, path: str, doc_shape, lateral_layout: str = "auto",
                     frame: dict | None = None) -> ScanResult:
    from shapemask_studio.app.overlays import repair_overlay
    from shapemask_studio.core.masks import frame_mask
    from shapemask_studio.core.scan_import import height_problem, load_scan, scan_masks

    predictor = _require_predictor(ctx)
    if lateral_layout != "auto":  # the "Side" box says the layout: the scan's lateral mask is drawn in it
        predictor = predictor.for_layout(lateral_layout)
    ctx.progress(0.1, "reading the scan")
    try:
        scan = load_scan(path, predictor=predictor, should_stop=ctx.should_stop, **(frame or {}))
    except Cancelled:
        return None
    if ctx.should_stop():
        return None
    problem = height_problem(scan)
    if problem:
        raise ShapeMaskError(f"{problem}: set its Unit (and Up) in the Scan panel")
    ctx.progress(0.6, "extracting the masks")
    sm = scan_masks(scan, predictor)
    repaired = {"front": repair_overlay(sm.front_raw, sm.front_clean, doc_shape),
                "lateral": repair_overlay(sm.lateral_raw, sm.lateral_clean, doc_shape)}
    display = scan_display_mesh(scan.vertices, scan.faces)
    # Framed at the canvas's size, as a mask image is (the 128 px network inputs, resampled, were coarser).
    masks = {v: (frame_mask(clean, out_px=int(doc_shape[0])) if doc_shape[0] == doc_shape[1] else framed)
             for v, clean, framed in (("front", sm.front_clean, sm.front), ("lateral", sm.lateral_clean, sm.lateral))}
    ctx.progress(1.0, "done")
    return ScanResult(path, scan, masks, dict(sm.repairs), list(scan.notices), repaired, display)


def _job_refine(ctx: JobContext, prediction, req: LiveRequest, iterations: int):
    from shapemask_studio.core.refine import NOISY_MASKS, ONE_MASK, refine

    predictor = _require_predictor(ctx)
    count = [0]

    def callback(i=None, n=None, *_args, **_kwargs):
        # refine calls callback(i, n) after step i of n.
        count[0] = count[0] + 1 if i is None else int(i)
        total = int(n) if n else iterations
        ctx.progress(min(count[0] / max(total, 1), 1.0), f"refining {count[0]}/{total}")

    t0 = time.perf_counter()
    result = refine(predictor, prediction, iterations=iterations, callback=callback, should_stop=ctx.should_stop)
    if ctx.worker._stopping.is_set():
        return None
    record = (result.repairs.get("refine") or [{}])[0]
    if record.get("stopped_early") == ONE_MASK:
        ctx.progress(1.0, "not refined: one mask")
    elif record.get("stopped_early") == NOISY_MASKS:
        ctx.progress(1.0, "not refined: " + ("repaired masks" if record.get("hand_made_repairs") else "IoU under the gate"))
    elif record.get("stopped_early"):  # converged, or out of its time budget, before the last step
        ctx.progress(1.0, f"refined ({record['stopped_early']})")
    if ctx.cancelled.is_set() and record.get("kept") != "refined":
        return None  # cancelled before it found a better body: nothing changes ("cancelled")
    # Cancelled midway with a better body: deliver the best found so far (its record says
    # "cancelled"), as the Refine panel promises.
    display, joints, frame = _placed(result, req.scan)
    ctx.worker.emit_result(ctx, "refine", LiveResult(req.key, result, display, frame, (time.perf_counter() - t0) * 1e3,
                                                     req.versions, ctx.worker.normals(display), joints))
    ctx.worker.emit_result(ctx, "extras", _extras(predictor, req, result, display, ctx.worker.smoother()))
    return None


def _job_swap(ctx: JobContext, masks: dict, net: str, lateral_layout: str = "auto") -> dict:
    """``masks``: {"A": {"front", "lateral"}, "B": {...}} -> the originals and the two exchanged bodies."""
    predictor = _require_predictor(ctx)
    a, b = masks["A"], masks["B"]
    for name, m in (("A", a), ("B", b)):
        for view in ("front", "lateral"):
            if m.get(view) is None:
                raise ShapeMaskError(f"subject {name} has no {view} mask drawn: swapping needs both views of A and B")
    combos = {
        "A": (a["front"], a["lateral"]),
        "A front + B lateral": (a["front"], b["lateral"]),
        "B front + A lateral": (b["front"], a["lateral"]),
        "B": (b["front"], b["lateral"]),
    }
    out = {}
    for i, (label, (f, lat)) in enumerate(combos.items()):
        ctx.progress(i / len(combos), f"reconstructing {label}")
        out[label] = predictor.predict(front=f, lateral=lat, net=net, render=False, lateral_layout=lateral_layout)
        if ctx.should_stop():
            return None
    return out


def _job_export(ctx: JobContext, files: dict) -> list:
    from shapemask_studio.core.export import write_all_atomic

    ready = {path: (build() if callable(build) else build) for path, build in files.items()}
    write_all_atomic(ready)
    return [str(p) for p in ready]


def _job_read_session(ctx: JobContext, path: str, doc_shape: tuple[int, int] | None = None):
    import dataclasses

    from shapemask_studio.core.session import MAX_SESSION_BYTES, check_session_size, load_session

    from shapemask_studio.app.document import resample_mask

    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            data = fh.read() if size <= MAX_SESSION_BYTES else b""  # (one too large is not read: refused below)
    except OSError as exc:
        raise ShapeMaskError(f"cannot read {path}: {exc.strerror or exc}") from exc
    try:
        check_session_size(size)
        state = load_session(data)
    except ShapeMaskError as exc:  # (say which file: several may be opened one after the other)
        raise ShapeMaskError(f"{os.path.basename(path)}: {exc}") from exc
    file_shape = list(state.mask_shape)
    if doc_shape is not None:
        state.subjects = {name: dataclasses.replace(st, front=resample_mask(st.front, doc_shape),
                                                    lateral=resample_mask(st.lateral, doc_shape))
                          for name, st in state.subjects.items()}
    return {"path": path, "state": state, "mask_shape": file_shape}


def _job_write_bytes(ctx: JobContext, path: str, data: bytes) -> str:
    from shapemask_studio.core.export import write_atomic

    write_atomic(path, data)
    return path
