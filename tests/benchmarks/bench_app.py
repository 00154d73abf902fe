"""Benchmark of the app with real widgets: stroke-to-body latency and painting throughput under inference.

Run by hand (not collected by pytest), under an X server::

    xvfb-run -a -s "-screen 0 1600x1000x24" .venv/bin/python tests/benchmarks/bench_app.py [--strokes 40] [--seconds 4]

1. *Latency*: a stroke is released on the frontal canvas; the time until the
   new mesh has been rendered in the 3D view (``MainWindow.latencies_ms``,
   measured from the mouse release event to the end of the VTK render).
   Target: p95 <= 40 ms. The worker's share (inference) and the 3D render's
   are reported beside it. Two kinds of stroke:

   - *timed* (the headline figure): a press, then a move every 16 ms (a 60 Hz
     mouse) for about 0.1 s, then the release, with the event loop running in
     between, as when a hand draws: the app's throttled predictions during the
     drag run as they do for a user;
   - *instant*: press, moves and release sent at once, so the release's
     prediction is the first one after the previous stroke's pause (the worst
     case: on this VM the weights and code are out of the caches by then).
2. *Throughput*: strokes (press, 2-3 moves, release, each followed by the event
   loop's processing and a repaint) as fast as possible for a few seconds,
   while every stroke sends a prediction, so inference runs all the time and
   results keep arriving. Target: >= 60 strokes/s.

Prints one JSON object; ``--out FILE`` writes it too.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

# As the app's entry point does, before numpy loads: one BLAS/OpenMP thread.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def _pcts(values) -> dict:
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return {"n": 0}
    return {"n": int(v.size), "p50": round(float(np.percentile(v, 50)), 1), "p95": round(float(np.percentile(v, 95)), 1),
            "max": round(float(v.max()), 1), "mean": round(float(v.mean()), 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--strokes", type=int, default=40, help="strokes for the latency measurement")
    ap.add_argument("--seconds", type=float, default=4.0, help="duration of the throughput measurement")
    ap.add_argument("--out", help="also write the JSON here")
    ap.add_argument("--worker-threads", choices=("app", "one", "two"), default="app",
                    help="the worker's Predictor: as the app loads it (two threads for a stroke's final body, one "
                         "during the drag), one thread always (parallel_views=False), or two always (True)")
    args = ap.parse_args(argv)

    os.environ["QT_QPA_PLATFORM"] = "xcb"
    from PySide6.QtCore import QEvent, QEventLoop, QPointF, Qt, QTimer
    from PySide6.QtGui import QMouseEvent
    from PySide6.QtWidgets import QApplication

    from shapemask_studio.app.main_window import MainWindow

    app = QApplication.instance() or QApplication(sys.argv[:1])
    loader = None
    if args.worker_threads != "app":
        from shapemask_studio.core.inference import Predictor

        both = args.worker_threads == "two"
        loader = lambda: Predictor.load(freeze=True, parallel_views=both)  # noqa: E731
    w = MainWindow(predictor_loader=loader, autosave_dir=False, recovery="discard")
    w.confirm_close_unsaved = False  # (the benchmark's strokes are not to be kept)
    w.show()

    def spin_until(cond, timeout_s=float(os.environ.get('BENCH_TIMEOUT_S', 300))):
        """Run the event loop until ``cond()``: the GUI thread waits in Qt, as in the real app.

        ``cond`` is checked when a job ends or a render is done (signals), with a slow
        timer as a fallback. (A busy loop of processEvents() + sleep(1 ms) takes the GIL
        a thousand times a second and doubles the worker's time; even a 2 ms polling
        timer wakes the GUI thread 500 times a second: both measured the benchmark,
        not the app.)
        """
        if cond():
            return
        t_end = time.monotonic() + timeout_s
        loop = QEventLoop()

        def check(*_):
            if cond() or time.monotonic() > t_end:
                loop.quit()

        signals = (w.worker.finished, w.worker.failed, w.body_view.rendered)
        for sig in signals:
            sig.connect(check, Qt.ConnectionType.QueuedConnection)  # after the window's own slots
        timer = QTimer()
        timer.setInterval(50)
        timer.timeout.connect(check)
        timer.start()
        loop.exec()
        timer.stop()
        for sig in signals:
            sig.disconnect(check)
        if not cond():
            raise TimeoutError(f"timed out: shown {w.subject.shown_id}, latest {w.subject.latest_id}, "
                               f"releases waiting {sorted(w._release_t)}, dropped {w.dropped_results}, "
                               f"worker busy {w.worker.busy()}, render pending {w.body_view.render_pending}")

    spin_until(lambda: bool(w.model_ready or w.model_error) and w.space_info is not None)
    if not w.model_ready:
        print(json.dumps({"error": w.model_error}))
        return 1
    w.start_from_mean()
    spin_until(w.settled)
    canvas = w.canvases["front"]
    doc = w.document("front")
    doc.radius_px = 6

    def send(kind, row, col, button, buttons):
        p = canvas.to_widget(row, col)
        ev = QMouseEvent(kind, QPointF(p), QPointF(canvas.mapToGlobal(p.toPoint())), button, buttons,
                         Qt.KeyboardModifier.NoModifier)
        QApplication.sendEvent(canvas, ev)

    def wait_ms(ms):
        """Let the event loop run for ``ms`` (timers fire, results land), without a busy loop."""
        loop = QEventLoop()
        QTimer.singleShot(int(ms), loop.quit)
        loop.exec()

    def stroke(points, button=Qt.MouseButton.LeftButton, between=None):
        """Press, moves and release through ``points``; ``between()`` runs after each event but the release."""
        send(QEvent.Type.MouseButtonPress, *points[0], button, button)
        for r, c in points[1:]:
            if between:
                between()
            send(QEvent.Type.MouseMove, r, c, button, button)
        if between:
            between()
        send(QEvent.Type.MouseButtonRelease, *points[-1], button, Qt.MouseButton.NoButton)

    mask = doc.snapshot()
    rows = np.flatnonzero(mask.any(axis=1))
    r_mid = int(rows[0] + 0.45 * (rows[-1] - rows[0]))
    edge = int(np.flatnonzero(mask[r_mid])[-1])
    bump = [(r_mid - 12 + 4 * i, edge + 3) for i in range(7)]

    # ------------------------------------------------------------ latency
    bump_added = [False]

    def latency_run(timed: bool) -> dict:
        w.latencies_ms.clear()
        worker_ms, render_ms = [], []
        parts_ms = {"prepare": [], "network": [], "vertices": [], "normals": []}
        reused = 0
        for _ in range(args.strokes):
            shown = w.subject.shown_id
            # Add the bump, then erase it: every stroke changes the mask (the count runs on across runs).
            button = Qt.MouseButton.LeftButton if bump_added[0] is False else Qt.MouseButton.RightButton
            bump_added[0] = not bump_added[0]
            stroke(bump, button, between=(lambda: wait_ms(16.0)) if timed else None)  # timed: a 60 Hz mouse
            n_before = len(w.latencies_ms)
            spin_until(lambda: len(w.latencies_ms) > n_before
                       or (w.subject.shown_id > shown and w.subject.shown_id >= w.subject.latest_id
                           and not w.body_view.render_pending))
            worker_ms.append(w.subject.shown.worker_ms)
            t = w.subject.shown.prediction.timings_ms
            reused += "lateral" in w.subject.shown.prediction.reused
            for k in ("prepare", "network", "vertices"):
                parts_ms[k].append(t.get(k, np.nan))
            parts_ms["normals"].append(w.subject.shown.worker_ms - t.get("total", np.nan))  # and the hand-over
            render_ms.append(w.body_view.last_render_ms)
            spin_until(w.settled)  # let the extras land too, so that strokes do not overlap
            wait_ms(150)  # a pause between strokes, as a hand makes
        return {
            "latency_release_to_rendered_ms": _pcts(w.latencies_ms),
            "worker_ms": _pcts(worker_ms),
            "worker_parts_p50_ms": {k: round(float(np.nanpercentile(v, 50)), 1) for k, v in parts_ms.items()},
            "render_3d_ms": _pcts(render_ms),
            "lateral_view_reused": f"{reused}/{args.strokes}",
        }

    timed = latency_run(timed=True)
    instant = latency_run(timed=False)

    # --------------------------------------------------------- throughput
    n = events = 0
    stroke_ms = []
    shown0 = w.subject.shown_id
    renders = [0]
    count_render = lambda: renders.__setitem__(0, renders[0] + 1)  # noqa: E731
    w.body_view.rendered.connect(count_render)
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < args.seconds:
        ts = time.perf_counter()
        button = Qt.MouseButton.LeftButton if n % 2 == 0 else Qt.MouseButton.RightButton
        points = bump[::2] if n % 4 < 2 else bump[1::2]
        stroke(points, button, between=app.processEvents)
        events += len(points) + 1  # a press, a move to each point after the first, a release
        app.processEvents()  # the release too
        canvas.repaint()
        stroke_ms.append((time.perf_counter() - ts) * 1e3)
        n += 1
    elapsed = time.perf_counter() - t0
    w.body_view.rendered.disconnect(count_render)
    results_during = w.subject.shown_id != shown0
    spin_until(w.settled)

    out = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}",
        "torch_threads": os.environ.get("SHAPEMASK_TORCH_THREADS", "1"),
        "weights": dict(w.worker.predictor.info) if w.worker.predictor is not None else None,
        "worker_threads": args.worker_threads,
        "window_px": [w.width(), w.height()],
        "view3d_px": [w.body_view.plotter.interactor.width(), w.body_view.plotter.interactor.height()],
        "timed_strokes": timed,
        "instant_strokes": instant,
        "throughput_strokes_per_s": round(n / elapsed, 1),
        # (each handled, and painted, by the event loop)
        "brush_events_per_s": round(events / elapsed, 1),
        "stroke_processing_ms": _pcts(stroke_ms),
        "bodies_shown_during_throughput": bool(results_during),
        "renders_3d_per_s_during_throughput": round(renders[0] / elapsed, 1),
        "dropped_stale_results": w.dropped_results,
    }
    w.close()
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
