"""Sessions in the window: save and open session files, autosave, and recovery at start.

:class:`SessionMixin` is part of :class:`MainWindow`; the file format is
:mod:`shapemask_studio.core.session`, and the files are read and written on
the worker.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from pathlib import Path

import numpy as np
from PySide6.QtCore import QStandardPaths, Qt
from PySide6.QtWidgets import QMessageBox

from shapemask_studio.app.actions import HEATMAPS
from shapemask_studio.app.document import resample_mask
from shapemask_studio.app.subjects import VIEWS
from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.export import MAX_HEIGHT_CM, MIN_HEIGHT_CM
from shapemask_studio.core.masks import LATERAL_LAYOUTS, LAYOUT_CHOICES
from shapemask_studio.core.session import SESSION_SUFFIX

AUTOSAVE_DELAY_MS = 2000  #: autosave this long after the last change
AUTOSAVE_MAX_WAIT_S = 30.0  #: ... or at the latest this long after the first change not autosaved
AUTOSAVE_ENV = "SHAPEMASK_AUTOSAVE_DIR"
AUTOSAVE_NAME = "autosave.smsession"
AUTOSAVE_LOCK_NAME = "autosave.lock"  #: held by the window that autosaves there
#: a session's pinned reference further than this from the mean, in standard deviations, is no body of the space
MAX_REFERENCE_SIGMA = 20.0


def default_autosave_dir() -> Path:
    env = os.environ.get(AUTOSAVE_ENV)
    if env:
        return Path(env)
    base = QStandardPaths.writableLocation(QStandardPaths.StandardLocation.AppDataLocation)
    return Path(base or Path.home() / ".local" / "share" / "shapemask-studio")


def _number(v) -> float | None:
    """A session setting's number as a float; None where it is none (a bool, a string), past a float's range
    or not finite."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return None
    try:
        v = float(v)
    except OverflowError:
        return None
    return v if math.isfinite(v) else None


class SessionMixin:
    """Session files and autosave for :class:`MainWindow` (uses its documents, settings and worker)."""

    def session_state(self):
        from shapemask_studio.core.session import SessionState, SubjectState

        d0 = self.subject.docs["front"]
        settings = {
            "radius_px": d0.radius_px, "tool": d0.tool, "mirror": self.act["mirror"].isChecked(),
            # every subject's stature; "height_cm" the shown one's, which is what older versions read
            "statures": {n: subj.height_cm for n, subj in self.subjects.items()},
            "height_cm": self.height_cm, "net": self.net, "side_layout": self.layout_choice, "heatmap": self.heatmap_mode,
            "show_outline": self.act["outline"].isChecked(), "show_joints": self.act["joints"].isChecked(),
            "show_ghost": self.act["ghost"].isChecked(), "show_skeleton": self.act["skeleton"].isChecked(),
            "overlap": self.act["overlap"].isChecked(), "scan": self.scan_name or None,
            "auto_refine": self.refine_panel.auto.isChecked(),
            "y_up": self.export_panel.y_up.isChecked(), "current_view": self.current_view,
            # what the lateral masks were drawn in: the "Side" box's layout, or the one the shown body's lateral
            # mask was read in, or the loaded networks' layout (None before they load)
            "lateral_layout": self._drawn_layout(),
            # what its reference coefficients mean (another body space makes them another body)
            "body_space": self.space_info.fingerprint if self.space_info is not None else None,
        }
        subjects = {n: SubjectState(s.docs["front"].snapshot(), s.docs["lateral"].snapshot(), f"Subject {n}")
                    for n, s in self.subjects.items()}
        return SessionState(subjects=subjects, active=self.active, settings=settings,
                            reference_coeffs=self.reference_coeffs)

    def apply_session(self, state) -> list[str]:
        """Load a session's masks (undoable), settings and reference; returns the subjects left out.

        Subjects are matched by name; a session none of whose subjects this app has
        is refused (nothing changes); one with some unknown subjects loads the others.
        """
        unknown = [n for n in state.subjects if n not in self.subjects]
        if len(unknown) == len(state.subjects):
            raise ShapeMaskError(f"the session's subjects ({', '.join(unknown)}) are none of this app's "
                                 f"({', '.join(self.subjects)}); nothing was loaded")
        self._end_strokes()  # (a stroke under way is the drawing's, one undo away: not part of the session's step)
        for name, st in state.subjects.items():
            subj = self.subjects.get(name)
            if subj is None:
                continue
            subj.min_valid_id = self.worker.next_id  # results for the old masks are stale
            with subj.history.step():  # one undo per subject takes the session's masks back
                for v in VIEWS:
                    m = getattr(st, v)
                    if not np.array_equal(resample_mask(m, self.doc_shape), subj.docs[v].mask):
                        subj.docs[v].set_mask(m)
        self._apply_settings(state.settings)
        # What the session does not hold goes: a scan (the file names it only), also one still being imported
        # (its masks would replace the session's), and a reference it has none of.
        if self.scan is not None or self._scan_job is not None:
            self.remove_scan(refit=False)
        made_in = state.settings.get("body_space")
        made_in = made_in if isinstance(made_in, str) else None
        problem = None if state.reference_coeffs is None else self._reference_problem(state.reference_coeffs, made_in)
        if problem:
            self._drop_session_reference(problem)
        elif state.reference_coeffs is not None:
            self._set_reference_coeffs(state.reference_coeffs)
            # (the body space still loading, e.g. an autosave restored at start: checked once it is there)
            self._reference_unchecked = (made_in,) if self.space_info is None else None
        elif self.reference_coeffs is not None:
            self._clear_reference()
        if state.active in self.subjects:
            self._show_subject(state.active)
        self._request_all()
        return unknown

    def _reference_problem(self, coeffs, made_in: str | None) -> str | None:
        """Why a session's pinned reference is not a body of the loaded body space (None: it is, or the space is
        not loaded yet). The same coefficients in another body space are another body."""
        if self.space_info is None:
            return None
        if made_in and made_in != self.space_info.fingerprint:
            return "was made with another body space"
        sigma = np.asarray(self.space.sigma, np.float64)
        c = np.asarray(coeffs, np.float64)
        if c.size != sigma.size:
            return f"has {c.size} coefficients where this body space has {sigma.size} (another body space)"
        if np.max(np.abs(c) / sigma) > MAX_REFERENCE_SIGMA:
            return f"lies past {MAX_REFERENCE_SIGMA:g} standard deviations of this body space: no body"
        return None

    def _drop_session_reference(self, problem: str) -> None:
        self.errors.append(f"session reference: {problem}")
        self.statusBar().showMessage(f"The session's pinned reference {problem}: not restored (pin the body "
                                     "again)", 10000)
        if self.reference_coeffs is not None:
            self._clear_reference()

    def check_session_reference(self) -> None:
        """Once the body space has loaded: drop a reference restored before it could be checked."""
        if self._reference_unchecked is None:
            return
        (made_in,), self._reference_unchecked = self._reference_unchecked, None
        problem = None if self.reference_coeffs is None else self._reference_problem(self.reference_coeffs, made_in)
        if problem:
            self._drop_session_reference(problem)

    def _apply_settings(self, s: dict) -> None:
        def get(key, typ, default=None):
            v = s.get(key, default)
            if typ == (int, float):
                v = _number(v)
                return default if v is None else v
            return v if isinstance(v, typ) else default

        r = get("radius_px", (int, float))
        if r is not None:
            self.set_radius(r)
        if get("tool", str) in ("brush", "eraser"):
            self.set_tool(s["tool"])
        if get("mirror", bool) is not None:
            self.set_mirror(s["mirror"])
        for name, h in self._session_statures(s).items():
            subj = self.subjects[name]
            if round(h, 1) != subj.height_cm:
                self.set_stature(subj, h)
                self._settings_changed()
                self._remeasure(subj)
        if get("net", str) in ("auto", "frontal", "lateral", "joint"):
            self.net_combo.setCurrentText(s["net"])
        side = get("side_layout", str)
        # (a layout these weights cannot read would give no body: "auto" then, which says what to redraw)
        readable = not self.model_ready or side == "auto" or side in (self.lateral_layout, *self.other_layouts)
        if side in LAYOUT_CHOICES and readable:
            self.layout_combo.setCurrentText(side)
        elif side in LAYOUT_CHOICES:
            self.layout_combo.setCurrentText("auto")
        if get("heatmap", str) in HEATMAPS:
            self.set_heatmap_mode(s["heatmap"])
        for key in ("outline", "joints", "ghost", "skeleton", "overlap"):
            v = get(f"show_{key}" if key != "overlap" else key, bool)
            if v is not None:
                self.act[key].setChecked(v)
        if get("auto_refine", bool) is not None:
            self.refine_panel.auto.setChecked(s["auto_refine"])
        if get("y_up", bool) is not None:
            self.export_panel.y_up.setChecked(s["y_up"])
        if get("current_view", str) in VIEWS:
            self._set_current_view(s["current_view"])

    def _session_statures(self, s: dict) -> dict:
        """{subject: stature in cm} of a session's settings: its "statures" where it has them (numbers in the
        plausible range, of subjects this app has: the others are left out), else its "height_cm" for every
        subject (a file of an older version, which had one stature for both)."""
        def plausible(v) -> bool:
            return v is not None and MIN_HEIGHT_CM <= v <= MAX_HEIGHT_CM

        statures = s.get("statures")
        if isinstance(statures, dict):
            return {n: _number(h) for n, h in statures.items() if n in self.subjects and plausible(_number(h))}
        h = _number(s.get("height_cm"))
        return {n: h for n in self.subjects} if plausible(h) else {}

    def save_session(self, path: str | None = None, ask: bool = False) -> int | None:
        """Save the session to ``path``; else to the session file opened or saved last (File > Save), or to a file
        asked for (the first save, File > Save as, ``ask``)."""
        from shapemask_studio.core.session import save_session

        path = path or (None if ask else self.session_path) or self._ask_save(
            "Save the session", f"ShapeMask session (*{SESSION_SUFFIX})",
            self.session_path or "session" + SESSION_SUFFIX, SESSION_SUFFIX)
        if not path:
            return None
        if not str(path).lower().endswith(SESSION_SUFFIX):  # (Body.SMSESSION is one: as _ask_save reads it)
            path = str(path) + SESSION_SUFFIX
        data = self._guard("Save session", lambda: save_session(self.session_state()))
        if data is None:
            return None
        job = self.worker.write_session(path, data)
        self._jobs[job] = "session_write"
        self._save_versions[job] = self.saved_state()
        return job

    def update_title(self) -> None:
        """The window's title: the session file's name (untitled before one is opened or saved), marked where
        the drawing has changes that file does not hold."""
        name = Path(self.session_path).name if self.session_path else "untitled"
        self.setWindowTitle(f"{name}[*] - ShapeMask Studio")
        self.setWindowModified(self._unsaved())

    def saved_state(self) -> tuple:
        """What a session file or an autosave holds: every subject's masks, and the settings that make
        its bodies (every subject's stature, the net, the side layout) and the pinned reference (a change of
        them alone was not "unsaved": closing removed the autosave and lost it)."""
        ref = None if self.reference_coeffs is None else np.asarray(self.reference_coeffs, np.float32).tobytes()
        # (the masks' pixels, not their versions: undone back to the saved masks, or a swap kept twice, is saved)
        return (tuple((name, tuple(subj.docs[v].digest() for v in VIEWS)) for name, subj in sorted(self.subjects.items())),
                (tuple((name, round(float(subj.height_cm), 3)) for name, subj in sorted(self.subjects.items())),
                 self.net, self.layout_choice, ref))

    def _on_session_write(self, job_id: int, path: str) -> None:
        self._saved(job_id)
        if path != self.session_path:  # (the autosave names the file it is of: a crash now restores it as this one's)
            self._settings_changed()
        self.session_path = path  # (File > Save writes here from now on)
        self.update_title()
        message = f"Session saved to {path}"
        if self.scan is not None:
            message += f" (without the scan {self.scan_name}: sessions keep no scans; import it again to fit onto it)"
        self.statusBar().showMessage(message, 10000 if self.scan is not None else 6000)
        then = self._after_save.pop(job_id, None)
        if then is not None:  # "Save" in the question at close, before opening or a new session: saved, so go on
            then()

    def _unsaved(self) -> bool:
        """Something is drawn that no session file holds as it is now."""
        return not all(d.is_empty for d in self._all_docs()) and self._saved_versions != self.saved_state()

    def drawing_at_risk(self) -> str | None:
        """Why closing now would lose the drawing, or None: nothing is drawn, a session file holds it as it
        is, or the autosave (written here to find out; again once the worker has stopped, where an autosave
        job of the worker's may still write an older one) does."""
        from shapemask_studio.core.export import write_atomic

        if not self._unsaved():
            return None
        if self.autosave_path is None:
            return "This window does not autosave (another window holds the autosave)"
        try:
            write_atomic(self.autosave_path, self._autosave_data())
        except (ShapeMaskError, OSError) as exc:
            return f"The autosave could not be written ({exc})"
        self._autosave_dirty = False
        return None

    def _ask_close_unsaved(self, why: str) -> None:
        """Save, discard or keep a drawing that closing would lose (window-modal, not blocking)."""
        if self._close_box is not None:
            return
        box = QMessageBox(QMessageBox.Icon.Warning, "Close ShapeMask Studio",
                          f"{why}, so closing now loses the drawing. Save it as a session first?",
                          QMessageBox.StandardButton.Save | QMessageBox.StandardButton.Discard
                          | QMessageBox.StandardButton.Cancel, self)
        box.setDefaultButton(QMessageBox.StandardButton.Save)
        box.setAttribute(Qt.WidgetAttribute.WA_DeleteOnClose)
        self._close_box = box

        def answered(_result) -> None:
            self._close_box = None
            choice = box.standardButton(box.clickedButton()) if box.clickedButton() else None
            if choice == QMessageBox.StandardButton.Discard:
                self._close_confirmed = True
                self.close()
            elif choice == QMessageBox.StandardButton.Save:
                job = self.save_session()  # (None: the user cancelled the file dialog)
                if job is not None:
                    self._after_save[job] = self.close

        box.finished.connect(answered)
        box.open()

    def _saved(self, job_id: int) -> None:
        """Session write ``job_id`` is on disk: the masks as they were when it was asked for are saved."""
        versions = self._save_versions.pop(job_id, None)
        if versions is not None:
            self._saved_versions = versions

    def close_autosave(self) -> None:
        """At a clean close: write the autosave, or, where the user saved the drawing as it is now to a
        session file, remove it (nothing to recover: the next start does not ask)."""
        if self.autosave_path is None:
            return
        if self._saved_versions == self.saved_state():
            self._autosave_timer.stop()
            try:
                self.autosave_path.unlink(missing_ok=True)
            except OSError:
                self.autosave_now(sync=True)  # (could not remove it: at least it holds the drawing as saved)
            return
        self.autosave_now(sync=True)

    def _ask_replace_drawing(self, title: str, doing: str, go_on) -> bool:
        """Before ``doing`` replaces a drawing no session file holds as it is: Save (then ``go_on()`` once it is
        written), Discard or Cancel. True: go on now (nothing unsaved, or Discard)."""
        self._end_strokes()
        if not self._unsaved():
            return True
        held = (f"changes not saved to {Path(self.session_path).name}" if self.session_path
                else "a drawing that no session file holds")
        answer = QMessageBox.question(
            self, title, f"This window has {held}. {doing} replaces it (it stays one Undo away until the window "
            "closes, and the autosave then holds the new one). Save it first?",
            QMessageBox.StandardButton.Save | QMessageBox.StandardButton.Discard | QMessageBox.StandardButton.Cancel,
            QMessageBox.StandardButton.Save)
        if answer == QMessageBox.StandardButton.Discard:
            return True
        if answer == QMessageBox.StandardButton.Save:
            job = self.save_session()  # (None: the file dialog cancelled)
            if job is not None:
                self._after_save[job] = go_on
        return False

    def new_session(self) -> None:
        """File > New session: every subject's masks cleared (one undo step each), no reference, scan or session
        file; asks first where the drawing is not saved."""
        if not self._ask_replace_drawing("New session", "A new session", self.new_session):
            return
        if self.scan is not None or self._scan_job is not None:
            self.remove_scan(refit=False)
        for subj in self.subjects.values():
            if not subj.is_empty():
                with subj.history.step():
                    for d in subj.docs.values():
                        d.clear()
        if self.reference_coeffs is not None:
            self._clear_reference()
        self._reference_unchecked = None
        self.session_path = None
        self._saved_versions = self.saved_state()
        self.update_title()
        self.statusBar().showMessage("New session (the drawing before it is one Undo away in each subject)", 8000)

    def open_session(self, path: str | None = None, confirm: bool = False) -> int | None:
        """Open a session file (asked for without ``path``), read on the worker. ``confirm`` (File > Open, a
        dropped file): ask first where it would replace a drawing no session file holds."""
        if confirm and not self._ask_replace_drawing("Open a session", "Opening a session",
                                                     lambda: self.open_session(path)):
            return None
        path = path or self._ask_open("Open a session", f"ShapeMask session (*{SESSION_SUFFIX});;All files (*)")
        if not path:
            return None
        job = self.worker.read_session(path, self.doc_shape)  # (resampled there: off the GUI thread)
        self._jobs[job] = "session_read"
        return job

    def _on_session_read(self, job_id: int, result: dict) -> None:
        unsaved = self._unsaved()
        try:
            left_out = self.apply_session(result["state"])
        except ShapeMaskError as exc:
            self.show_error(str(exc), "Open session")
            return
        kept = [n for n in self.subjects if n not in result["state"].subjects and not self.subjects[n].is_empty()]
        name = Path(result["path"]).name
        lost = self._read_with_less(left_out, result.get("mask_shape") or self.doc_shape)
        if not kept and not lost:
            self._saved_versions = self.saved_state()  # the file holds the drawing as it is now
        # (else a subject the file does not hold keeps its drawing, which no file holds: closing asks, or autosaves)
        # A file read with less than it holds is not written over by File > Save (it would lose the rest).
        self.session_path = None if lost else result["path"]
        self.update_title()
        message = f"Opened {name}"
        if lost:
            message += f" ({'; '.join(lost)}): Save asks for a new name, so that {name} keeps them"
        if kept:
            message += f"; subject {', '.join(kept)} kept {'its' if len(kept) == 1 else 'their'} own masks"
        if unsaved:
            message += ". The unsaved drawing it replaced is one Undo (Ctrl+Z) away in each subject"
        scan = result["state"].settings.get("scan")
        if isinstance(scan, str) and scan:
            message += f". It was saved with the scan {scan} loaded: sessions keep no scans; import it again to fit onto it"
        drawn_for = self.layout_mismatch(result["state"].settings)
        if drawn_for:
            message += (f". Its lateral masks were drawn for the {drawn_for} lateral layout; these networks read "
                        f"the {self.lateral_layout} one ({LATERAL_LAYOUTS[self.lateral_layout]}): redraw them for "
                        "the best body")
        self.statusBar().showMessage(message, 20000 if drawn_for else 10000)

    def _read_with_less(self, left_out: list, file_shape) -> list[str]:
        """What a session file holds that this window did not take: subjects it has not, masks of another size
        (resampled); in words, for the status bar."""
        file_shape = tuple(int(x) for x in file_shape)
        return ([f"subjects {', '.join(left_out)} left out"] if left_out else []) + (
            [f"its {file_shape[1]}x{file_shape[0]} px masks resampled to {self.doc_shape[1]}x{self.doc_shape[0]}"]
            if file_shape != tuple(self.doc_shape) else [])

    def _drawn_layout(self) -> str | None:
        if self.layout_choice != "auto":
            return self.layout_choice
        shown = self.subject.shown
        read = shown.prediction.lateral_layout if shown is not None else None
        return read or self.lateral_layout

    def layout_mismatch(self, settings: dict) -> str | None:
        """The lateral layout a session's masks were drawn for, where it is not the loaded networks' (a
        session from before the layouts were recorded was drawn for the paper's) and not one whose weights
        are there too (``other_layouts``); else None."""
        drawn_for = settings.get("lateral_layout")
        drawn_for = drawn_for if isinstance(drawn_for, str) and drawn_for in LATERAL_LAYOUTS else "paper"
        if self.lateral_layout is None or drawn_for == self.lateral_layout or drawn_for in self.other_layouts:
            return None
        return drawn_for

    # ----------------------------------------------------------- autosave
    def _claim_autosave(self, folder: Path) -> Path | None:
        """The autosave file in ``folder``, where no other running window holds it (a lock file that a
        crashed process leaves is taken over); else None: this window does not autosave (two windows would
        write over each other's drawings, and the second would offer to "recover" the first's), and says so."""
        from PySide6.QtCore import QLockFile

        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            self.errors.append(f"autosave folder {folder}: {exc}")
            self.statusBar().showMessage(f"No autosave: cannot create {folder} ({exc.strerror or exc})", 15000)
            return None
        lock = QLockFile(str(folder / AUTOSAVE_LOCK_NAME))
        lock.setStaleLockTime(0)  # held as long as its process lives, however long that is
        if not lock.tryLock(200):
            if lock.error() == QLockFile.LockError.LockFailedError:
                self.statusBar().showMessage("Another ShapeMask Studio window holds the autosave: this one does "
                                             "not autosave; save your session (File > Save session) to keep its "
                                             "drawing", 20000)
            else:  # (a folder that cannot be written: say so, not that another window holds it)
                why = f"No autosave: the folder {folder} cannot be written"
                self.errors.append(why)
                self.statusBar().showMessage(why + "; save your session (File > Save session) to keep the "
                                             "drawing", 20000)
            return None
        self._autosave_lock = lock
        return folder / AUTOSAVE_NAME

    def _autosave_data(self) -> bytes:
        """The autosave file's bytes, its folder made (raises ShapeMaskError or OSError)."""
        from shapemask_studio.core.session import save_session

        self.autosave_path.parent.mkdir(parents=True, exist_ok=True)
        state = self.session_state()
        state.settings["session_path"] = self.session_path  # (recovered, the drawing is of that file still)
        return save_session(state)

    def autosave_now(self, sync: bool = False) -> None:
        """Write the autosave file (on the worker, or here when ``sync``, e.g. while closing)."""
        self._autosave_timer.stop()
        if self.autosave_path is None or not self._autosave_dirty:
            return
        try:
            data = self._autosave_data()
            if sync:
                from shapemask_studio.core.export import write_atomic

                write_atomic(self.autosave_path, data)
            else:
                self._jobs[self.worker.write_session(str(self.autosave_path), data, kind="autosave")] = "autosave"
            self._autosave_dirty = False
        except (ShapeMaskError, OSError) as exc:
            self.errors.append(str(exc))
            self.statusBar().showMessage(f"Autosave failed: {exc}", 10000)

    def _on_autosave(self, job_id: int, path: str) -> None:
        pass

    def _aside_path(self, kind: str) -> Path:
        """A free name beside the autosave for a copy of it set aside (``autosave.<kind>-<time>.smsession``:
        one set aside earlier is never written over)."""
        stem = f"autosave.{kind}-{time.strftime('%Y%m%d-%H%M%S')}"
        path, n = self.autosave_path.with_name(stem + SESSION_SUFFIX), 1
        while path.exists():
            path, n = self.autosave_path.with_name(f"{stem}-{n}{SESSION_SUFFIX}"), n + 1
        return path

    def _set_autosave_aside(self, what: str, exc: Exception) -> None:
        """An autosave that could not be read or restored: moved aside (kept, not offered again; one from a
        newer version opens there with File > Open session)."""
        bad = self._aside_path("unread")
        try:
            os.replace(self.autosave_path, bad)
        except OSError:
            pass
        self.show_error(f"The autosaved session could not be {what} ({exc}); it was moved to {bad.name} in "
                        f"{bad.parent}.", "Recovery", modal_box=False)

    def _offer_recovery(self, policy: str) -> None:
        from shapemask_studio.core.session import load_session

        path = self.autosave_path
        if path is None or not path.exists():
            return
        try:
            state = load_session(path.read_bytes())
        except Exception as exc:  # (any failure: the app must start, and must not meet this file again)
            self._set_autosave_aside("read", exc)
            return
        if state.is_empty():
            return
        if policy == "ask":
            answer = QMessageBox.question(self, "Recover your drawing?",
                                          "ShapeMask Studio found the masks of your last session. Restore them?",
                                          QMessageBox.StandardButton.Yes | QMessageBox.StandardButton.No,
                                          QMessageBox.StandardButton.Yes)
            policy = "restore" if answer == QMessageBox.StandardButton.Yes else "discard"
        if policy == "restore":
            try:
                left_out = self.apply_session(state)
            except Exception as exc:  # e.g. written by another program: set aside, start empty
                self._set_autosave_aside("restored", exc)
                return
            lost = self._read_with_less(left_out, state.mask_shape)
            of = state.settings.get("session_path")
            # (restored with less than it holds, the drawing is no longer that file's: Save asks for a name)
            if isinstance(of, str) and of and Path(of).is_file() and not lost:
                self.session_path = of  # (File > Save writes there; the title marks the changes it lacks)
                self.update_title()
            if not lost:
                self.statusBar().showMessage(
                    "Restored the autosaved session" + (f": its changes are not saved to {Path(of).name} yet "
                                                        "(File > Save)" if self.session_path else ""), 10000)
                return
            # The next autosave writes what this window holds: the file as it was is kept first.
            kept = self._aside_path("restored")
            try:
                shutil.copy2(path, kept)
                where = f"the autosave as it was is kept as {kept.name} in {kept.parent}"
            except OSError as exc:
                where = f"the autosave as it was could not be kept ({exc.strerror or exc})"
            self.show_error(f"Restored the autosaved session ({'; '.join(lost)}): {where}.", "Recovery",
                            modal_box=False)
        else:
            try:
                os.replace(path, self._aside_path("previous"))  # (an earlier one is not written over)
            except OSError:
                pass

