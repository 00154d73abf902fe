"""Stage configs: one frozen dataclass per stage, overridden by ``--key=value`` or TOML."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any, get_type_hints

REPO = Path(__file__).resolve().parents[1]


def torchrun_world() -> int:
    """How many processes torchrun started this one among (1 outside torchrun)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def single_process_refusal(stage: str) -> str | None:
    """Why ``stage`` cannot run here, where it is started as one of several torchrun ranks (only train-branch
    runs so: the others would all write the same files, and ``all`` would start branch trainers that share one
    rank); None where it can."""
    if stage == "train-branch" or torchrun_world() == 1:
        return None
    return f"{stage} runs as one process; only train-branch runs under torchrun"


_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


def _coerce(value: str, typ: Any) -> Any:
    """A ``--key=value`` string as the field's type (ValueError where it is not one: ``--ship=ture`` was False)."""
    if typ is bool:
        if value.lower() not in _TRUE + _FALSE:
            raise ValueError("expected true or false")
        return value.lower() in _TRUE
    if typ in (int, float, str):
        return typ(value)
    if _is_tuple(typ):
        return _tuple_of(typ, [v.strip() for v in value.split(",") if v.strip()])
    return json.loads(value)


def _is_tuple(typ: Any) -> bool:
    return getattr(typ, "__origin__", None) is tuple or typ is tuple


def _tuple_of(typ: Any, items: list) -> tuple:
    """``items`` as the tuple field's elements (``tuple[float, ...]``: each a float), checked as a value."""
    args = [a for a in getattr(typ, "__args__", ()) if a is not Ellipsis]
    elem = args[0] if args else None
    if elem in (int, float, bool, str):
        return tuple(_from_toml(v, elem) for v in items)
    return tuple(items)


def _from_toml(value: Any, typ: Any) -> Any:
    """A TOML value (or a command line's string) as the field's type; ValueError where it is not one."""
    if isinstance(value, str) and typ is not str:
        return _coerce(value, typ)
    if _is_tuple(typ):
        if not isinstance(value, list):
            raise ValueError(f"expected a list, got {value!r}")
        return _tuple_of(typ, value)
    if typ is str and not isinstance(value, str) or typ is bool and not isinstance(value, bool) or typ is int and (
            isinstance(value, bool) or not isinstance(value, int)) or typ is float and (
            isinstance(value, bool) or not isinstance(value, (int, float))):
        name = getattr(typ, "__name__", str(typ))
        raise ValueError(f"expected {name}, got {value!r}")
    return float(value) if typ is float else value


def config_help(cls) -> str:
    """The options of a stage's config: ``--name=default``, one a line, after the class's own description."""
    doc = (cls.__doc__ or "").strip()
    lines = [doc, "", "options (--name=value; --config=file.toml sets several):"] if doc else ["options:"]
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else "(required)")
        if isinstance(default, tuple):
            default = ",".join(map(str, default))
        lines.append(f"  --{f.name}={default}")
    return "\n".join(lines)


def parse_overrides(cls, args: list[str], base: Any | None = None):
    """Build ``cls`` from ``--key=value`` args (and ``--config=file.toml``) over ``base``; an unknown key or a
    value of the wrong type is refused with a message (SystemExit), from the command line as from the file."""
    hints = get_type_hints(cls)
    values = dataclasses.asdict(base) if base is not None else {}

    def known(key: str, where: str) -> None:
        if key not in hints:
            names = ", ".join(f.name for f in dataclasses.fields(cls))
            raise SystemExit(f"unknown option {where}{key} for {cls.__name__}; known: {names}")

    for arg in args:
        if not arg.startswith("--") or "=" not in arg:
            raise SystemExit(f"expected --key=value, got {arg!r}")
        key, value = arg[2:].split("=", 1)
        key = key.replace("-", "_")
        if key == "config":
            try:
                with open(value, "rb") as fh:
                    table = tomllib.load(fh)
            except OSError as exc:
                raise SystemExit(f"--config: cannot read {value}: {exc.strerror or exc}") from None
            except tomllib.TOMLDecodeError as exc:
                raise SystemExit(f"--config: {value} is not TOML: {exc}") from None
            for k, v in table.items():
                k = k.replace("-", "_")
                known(k, f"{value}: ")
                try:
                    values[k] = _from_toml(v, hints[k])
                except (ValueError, TypeError) as exc:
                    raise SystemExit(f"{value}: {k} = {v!r}: {exc}") from None
            continue
        known(key, "--")
        try:
            values[key] = _coerce(value, hints[key])
        except (ValueError, TypeError) as exc:  # (json.JSONDecodeError is a ValueError)
            want = getattr(hints[key], "__name__", str(hints[key]))
            raise SystemExit(f"--{key}={value}: not a {want} ({exc})") from None
    try:
        return cls(**values)
    except (ValueError, TypeError) as exc:  # (a config's own checks, in __post_init__)
        raise SystemExit(f"{cls.__name__}: {exc}") from None


def repo_relative(path: Path) -> str:
    """A path as recorded in run files and manifests: relative to the repository where it lies in it."""
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


def git_commit() -> str:
    """The current commit (with '+dirty' when the tree has changes), or 'unknown'."""
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO, capture_output=True, text=True, check=True,
        ).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def write_run_record(run_dir: Path, stage: str, config: Any, resumed: bool = False) -> None:
    """Write ``config.json`` (config, stage, commit, python) into a run directory. ``resumed``: the run goes on
    from its checkpoint: ``commit`` stays the one it began at, and this commit is added to ``resumed_at``."""
    run_dir.mkdir(parents=True, exist_ok=True)
    record = {
        "stage": stage,
        "config": dataclasses.asdict(config),
        "commit": git_commit(),
        "python": sys.version.split()[0],
    }
    old_path = run_dir / "config.json"
    if resumed and old_path.is_file():
        try:
            old = json.loads(old_path.read_text())
        except (OSError, ValueError):
            old = {}
        if isinstance(old, dict) and old.get("commit"):
            record["resumed_at"] = [*old.get("resumed_at", []), record["commit"]]
            record["commit"] = old["commit"]
    (run_dir / "config.json").write_text(json.dumps(record, indent=2, default=str))
