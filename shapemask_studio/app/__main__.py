"""``shapemask-studio [--front PNG] [--lateral PNG] [--scan MESH] [--screenshot OUT.png]``.

Opens the app with what it was given. With ``--screenshot`` it loads that,
waits until the body is shown (and everything asked for has arrived), saves a
PNG of the whole window and exits: 0 when all went well, 1 when something
could not be loaded (the screenshot is still written, the messages go to
stderr), 2 when it timed out.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

SCREENSHOT_TIMEOUT_S = 300.0
SETTLE_MS = 400  #: after everything arrived, let the window paint once more


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="shapemask-studio",
                                description="ShapeMask Studio: paint two masks, get a 3D body.")
    p.add_argument("--front", metavar="PNG", help="frontal mask image (any size; a light body on black: "
                                                  "brighter than half the value range is body)")
    p.add_argument("--lateral", metavar="PNG", help="lateral mask image")
    p.add_argument("--scan", metavar="MESH", help="a body scan to import (OBJ, PLY, STL, ...)")
    p.add_argument("--session", metavar="FILE", help="a session file to open")
    p.add_argument("--screenshot", metavar="OUT.png",
                   help="save a screenshot of the window once the body is shown, then exit")
    p.add_argument("--size", metavar="WxH", default=None, help="window size, e.g. 1560x920")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    # Before numpy loads: BLAS/OpenMP pools on one thread (the worker's products are
    # small; idle pool threads spinning on two cores slow the brush and the worker).
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from PySide6.QtCore import QTimer
    from PySide6.QtWidgets import QApplication

    from shapemask_studio.app.main_window import APP_NAME, MainWindow, install_excepthook

    app = QApplication.instance() or QApplication(sys.argv[:1])
    app.setApplicationName(APP_NAME)
    app.setOrganizationName("ShapeMask")
    shot = args.screenshot
    window = MainWindow(autosave_dir=False if shot else None, recovery="discard" if shot else "ask")
    install_excepthook(window)
    if args.size:
        w, h = (int(x) for x in args.size.lower().split("x"))
        window.resize(w, h)
    window.show()
    if args.session:
        window.open_session(args.session)
    for view, path in (("front", args.front), ("lateral", args.lateral)):
        if path:
            window.load_mask_image(view, path)

    state = {"scan_sent": False, "t0": time.monotonic(), "settled_at": None, "rc": None}

    def step() -> None:
        if args.scan and not state["scan_sent"] and (window.model_ready or window.model_error):
            state["scan_sent"] = True
            window.import_scan(args.scan)
        if not shot:
            return
        waiting_scan = bool(args.scan) and not state["scan_sent"]
        timed_out = time.monotonic() - state["t0"] > SCREENSHOT_TIMEOUT_S
        if not timed_out and (waiting_scan or not window.settled()):
            state["settled_at"] = None
            return
        now = time.monotonic()
        if state["settled_at"] is None and not timed_out:
            state["settled_at"] = now  # settled: give the window one more paint
            return
        if not timed_out and now - state["settled_at"] < SETTLE_MS / 1000:
            return
        timer.stop()
        image = window.grab_window()
        ok = image.save(os.fspath(shot))
        for message in window.errors:
            print(f"shapemask-studio: {message}", file=sys.stderr)
        if not ok:
            print(f"shapemask-studio: cannot write {shot}", file=sys.stderr)
        state["rc"] = 2 if timed_out else (1 if (window.errors or not ok) else 0)
        window.close()
        app.quit()

    timer = QTimer()
    timer.setInterval(100)
    timer.timeout.connect(step)
    timer.start()
    rc = app.exec()
    return state["rc"] if state["rc"] is not None else rc


if __name__ == "__main__":
    sys.exit(main())
