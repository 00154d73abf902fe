"""Where the shipped resources are found: a source checkout's folder, or the installed package's own copy."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def test_an_installed_package_ignores_a_stray_resources_folder_beside_it(tmp_path):
    """Installed, the package's parent is site-packages: a ``resources/`` folder there (another package's) is not
    ours, and the package's own copy is used."""
    site = tmp_path / "site-packages"
    (site / "shapemask_studio" / "core").mkdir(parents=True)
    for name in ("__init__.py", "core/__init__.py", "core/resources.py", "core/errors.py"):
        shutil.copy(REPO / "shapemask_studio" / name, site / "shapemask_studio" / name)
    (site / "shapemask_studio" / "__init__.py").write_text("")
    (site / "shapemask_studio" / "core" / "__init__.py").write_text("")
    (site / "shapemask_studio" / "resources").mkdir()
    (site / "shapemask_studio" / "resources" / "__init__.py").write_text("")
    (site / "resources").mkdir()  # someone else's
    env = {k: v for k, v in os.environ.items() if k != "SHAPEMASK_RESOURCES"}
    env["PYTHONPATH"] = str(site)
    out = subprocess.run([sys.executable, "-c", "from shapemask_studio.core.resources import resources_dir; "
                          "print(resources_dir())"], env=env, cwd=tmp_path, capture_output=True, text=True, check=True)
    assert Path(out.stdout.strip()) == site / "shapemask_studio" / "resources"


def test_a_source_checkout_uses_its_top_level_folder(monkeypatch):
    import shapemask_studio.core.resources as res

    monkeypatch.delenv("SHAPEMASK_RESOURCES", raising=False)
    if Path(res.__file__).resolve().parents[2] != REPO:
        pytest.skip("the package is installed from a wheel here, not from this checkout")
    assert res.resources_dir() == REPO / "resources"
