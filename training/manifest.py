"""``resources/manifest.json``: which config and commit produced each shipped artefact."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
from pathlib import Path

from shapemask_studio.core.resources import sha256_of
from training.config import git_commit


def record_artefact(resources: Path, name: str, stage: str, config, extra: dict | None = None,
                    commit: str | None = None) -> None:
    """Add or replace the manifest entry of ``resources/name``; ``commit``: the tree's commit when the artefact
    was written (by default now, which a tree the artefact itself just changed reports as dirty)."""
    path = resources / "manifest.json"
    manifest = json.loads(path.read_text()) if path.exists() else {"artefacts": {}}
    manifest["artefacts"][name] = {
        "stage": stage,
        "sha256": sha256_of(resources / name),
        "config": dataclasses.asdict(config) if dataclasses.is_dataclass(config) else config,
        "commit": commit or git_commit(),
        "created_utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        **(extra or {}),
    }
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(manifest, indent=2, sort_keys=True, default=str))
    tmp.replace(path)
