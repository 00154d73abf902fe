"""``shapemask-studio [--front PNG] [--lateral PNG] [--b-front PNG] [--b-lateral PNG] [--swap VIEW]
[--scan MESH] [--session FILE] [--screenshot OUT.png]``.

Opens the app with what it was given (``--b-front``, ``--b-lateral``: subject B's masks; ``--swap``: once
both subjects' masks are in, show that view's masks swapped between them). With ``--screenshot`` it loads that,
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
from pathlib import Path

SCREENSHOT_TIMEOUT_S = 300.0
SETTLE_MS = 400  #: after everything arrived, let the window paint once more
SCREENSHOT_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")  #: what the screenshot can be written as


def _window_size(text: str) -> tuple[int, int]:
    """``WxH`` (e.g. 1560x920) -> (W, H); argparse's usage error otherwise."""
    parts = text.lower().split("x")
    try:
        w, h = (int(x) for x in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not WIDTHxHEIGHT in pixels, e.g. 1560x920") from None
    if not (100 <= w <= 20000 and 100 <= h <= 20000):
        raise argparse.ArgumentTypeError(f"{text!r}: width and height from 100 to 20000 pixels")
    return w, h


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="shapemask-studio",
                                description="ShapeMask Studio: paint two masks, get a 3D body.")
    p.add_argument("--front", metavar="PNG", help="subject A's frontal mask image (any size; a light body on "
                                                  "black: anything not black is body)")
    p.add_argument("--lateral", metavar="PNG", help="subject A's lateral mask image")
    p.add_argument("--b-front", metavar="PNG", help="subject B's frontal mask image")
    p.add_argument("--b-lateral", metavar="PNG", help="subject B's lateral mask image")
    p.add_argument("--swap", choices=("lateral", "front"),
                   help="once both subjects have masks, show the bodies with this view's masks swapped")
    p.add_argument("--scan", metavar="MESH", help="a body scan to import (OBJ, PLY, STL, ...)")
    p.add_argument("--session", metavar="FILE", help="a session file to open")
    p.add_argument("--screenshot", metavar="OUT.png",
                   help="save a screenshot of the window once the body is shown, then exit")
    p.add_argument("--size", metavar="WxH", type=_window_size, default=None, help="window size, e.g. 1560x920")
    args = p.parse_args(argv)
    if args.screenshot:
        shot = Path(args.screenshot)
        # (said now, not after loading everything and waiting for the body)
        if shot.suffix.lower() not in SCREENSHOT_SUFFIXES:
            p.error(f"--screenshot {args.screenshot}: name a {', '.join(SCREENSHOT_SUFFIXES)} file")
        if not shot.resolve().parent.is_dir():
            p.error(f"--screenshot {args.screenshot}: no folder {shot.resolve().parent}")
        for flag in ("front", "lateral", "b_front", "b_lateral", "scan", "session"):
            given = getattr(args, flag)
            if given and shot.exists() and Path(given).exists() and shot.samefile(given):
                p.error(f"--screenshot {args.screenshot} is the --{flag.replace('_', '-')} file: it would be overwritten")
    return args


def _save_atomically(image, path: str) -> bool:
    """Write a QImage to ``path`` through a temporary file beside it: an old file there stays whole if it fails."""
    target = Path(path)
    tmp = target.with_name(f".{target.stem[:40]}.{os.getpid()}.tmp{target.suffix}")
    try:
        if not image.save(os.fspath(tmp)):
            return False
        os.replace(tmp, target)
        return True
    except OSError:
        return False
    finally:
        tmp.unlink(missing_ok=True)


def _no_display() -> str | None:
    """Why the app cannot open a window here (Linux without a display: Qt's own message blames a missing
    library), or None."""
    if not sys.platform.startswith("linux") or os.environ.get("QT_QPA_PLATFORM"):
        return None
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    return ("shapemask-studio: no display to open a window on (DISPLAY and WAYLAND_DISPLAY are unset). Run it on "
            "a desktop, or off screen for a picture: xvfb-run -a shapemask-studio ... --screenshot shot.png "
            "(the CLI, shapemask, needs no display)")


def main(argv=None) -> int:
    args = parse_args(argv)
    why = _no_display()
    if why:
        print(why, file=sys.stderr)
        return 2
    # Before numpy loads: BLAS/OpenMP pools on one thread (the worker's products are
    # small; idle pool threads spinning on two cores slow the brush and the worker).
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from PySide6.QtCore import QCoreApplication, QEvent, QTimer
    from PySide6.QtWidgets import QApplication

    from shapemask_studio.app.main_window import APP_NAME, MainWindow, install_excepthook

    app = QApplication.instance() or QApplication(sys.argv[:1])
    app.setApplicationName(APP_NAME)
    app.setOrganizationName("ShapeMask")
    shot = args.screenshot
    window = MainWindow(autosave_dir=False if shot else None, recovery="discard" if shot else "ask")
    install_excepthook(window)
    window.confirm_close_unsaved = not shot  # (a screenshot's masks come from files: nothing to lose)
    if args.size:
        window.resize(*args.size)
    window.show()
    if args.session:
        window.open_session(args.session)
    for view, path, subject in (("front", args.front, "A"), ("lateral", args.lateral, "A"),
                                ("front", args.b_front, "B"), ("lateral", args.b_lateral, "B")):
        if path:
            window.load_mask_image(view, path, subject)

    state = {"scan_sent": False, "swap_sent": not args.swap, "t0": time.monotonic(), "settled_at": None, "rc": None}

    def step() -> None:
        if args.scan and not state["scan_sent"] and (window.model_ready or window.model_error):
            state["scan_sent"] = True
            window.import_scan(args.scan)
        if not state["swap_sent"] and (window.model_error or (window.model_ready and window.settled())):
            state["swap_sent"] = True
            if window.model_ready:  # (else the load error is the message; the swap job says what mask is missing)
                window.swap(args.swap)
        if not shot:
            return
        waiting_scan = bool(args.scan) and not state["scan_sent"]
        waiting_swap = not state["swap_sent"] or (
            args.swap and window.model_ready and window.swap_result is None and not window.errors)
        timed_out = time.monotonic() - state["t0"] > SCREENSHOT_TIMEOUT_S
        if not timed_out and (waiting_scan or waiting_swap or not window.settled()):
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
        ok = _save_atomically(image, shot)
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
    # Closing the last window posts a Quit of its own beside app.quit()'s: the one left over would end the next
    # event loop of a process that goes on (the tests, an app that embeds this one) before it starts, for good.
    QCoreApplication.removePostedEvents(app, QEvent.Type.Quit)
    return state["rc"] if state["rc"] is not None else rc


if __name__ == "__main__":
    sys.exit(main())
