"""The rooms of STYLE.md: ``core`` and ``training`` never import Qt, pyvistaqt or ``app``.

Checked two ways: every module is imported in a fresh interpreter where those
imports raise, and import-linter's static contract (pyproject.toml) passes.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

IMPORTER = textwrap.dedent(
    r"""
    import importlib, json, pkgutil, sys, traceback

    BLOCKED = ("PySide6", "PySide2", "PyQt5", "PyQt6", "shiboken6", "qtpy", "pyvistaqt", "shapemask_studio.app")

    class Blocker:
        # Refuses the GUI stack (and, while the core is imported, the training pipeline), and records who asked.
        training_blocked = False

        def find_spec(self, name, path=None, target=None):
            if any(name == b or name.startswith(b + ".") for b in BLOCKED):
                raise ImportError(f"blocked GUI import: {name}")
            if self.training_blocked and (name == "training" or name.startswith("training.")):
                raise ImportError(f"blocked training import: {name}")
            return None

    blocker = Blocker()
    sys.meta_path.insert(0, blocker)

    # Optional dependencies of `training` (the [train] extra) may be absent.
    OPTIONAL = {"anny", "sklearn"}
    result = {"imported": [], "blocked": {}, "skipped": {}, "errors": {}}
    for root in ("shapemask_studio.core", "training"):
        blocker.training_blocked = root == "shapemask_studio.core"
        package = importlib.import_module(root)
        names = [root] + [m.name for m in pkgutil.walk_packages(package.__path__, root + ".")]
        for name in names:
            try:
                importlib.import_module(name)
            except ImportError as exc:
                text = "".join(traceback.format_exception(exc))
                if "blocked GUI import" in text or "blocked training import" in text:
                    result["blocked"][name] = text
                elif getattr(exc, "name", None) in OPTIONAL:
                    result["skipped"][name] = str(exc)
                else:
                    result["errors"][name] = text
            except Exception as exc:
                result["errors"][name] = "".join(traceback.format_exception(exc))
            else:
                result["imported"].append(name)
    result["gui_loaded"] = sorted(m for m in sys.modules if any(m == b or m.startswith(b + ".") for b in BLOCKED))
    print(json.dumps(result))
    """
)


def test_core_and_training_import_without_qt():
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("QT_API", None)
    proc = subprocess.run(
        [sys.executable, "-c", IMPORTER], cwd=REPO, env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert not result["blocked"], "GUI imported from:\n" + "\n".join(result["blocked"].values())
    assert not result["errors"], "\n".join(result["errors"].values())
    assert not result["gui_loaded"]
    imported = set(result["imported"])
    assert {"shapemask_studio.core", "shapemask_studio.core.masks", "shapemask_studio.core.body_space"} <= imported
    assert "training" in imported


def _lint_imports() -> str | None:
    local = Path(sys.executable).with_name("lint-imports")
    return str(local) if local.exists() else shutil.which("lint-imports")


@pytest.mark.skipif(_lint_imports() is None, reason="import-linter is not installed")
def test_import_linter_contract():
    proc = subprocess.run([_lint_imports()], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert " 0 broken" in proc.stdout, proc.stdout


def test_the_window_imports_without_torch():
    """torch (seconds to import) comes with the networks, on the worker: the window's modules do not import it,
    so that the window shows before it."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "QT_QPA_PLATFORM": "offscreen"}
    code = "import sys, shapemask_studio.app.main_window; print('torch' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "False"
