"""``python -m training <stage> [--key=value ...]``; ``python -m training all --preset smoke|full``."""

from __future__ import annotations

import importlib
import sys

#: stage -> (module, config class, function): the function runs the config built from ``--key=value`` args
CONFIGURED = {
    "space": ("training.space", "SpaceConfig", "run"),
    "augment": ("training.augment.pipeline", "AugmentConfig", "run"),
    "render": ("training.dataset", "RenderConfig", "run"),
    "train-branch": ("training.train", "BranchConfig", "run_branch"),
    "extract-features": ("training.train", "FeatureConfig", "run_features"),
    "train-joint": ("training.train", "JointConfig", "run_joint"),
    "evaluate": ("training.evaluate", "EvalConfig", "run"),
    "layout": ("training.layout", "LayoutConfig", "run"),
}
STAGES = (*CONFIGURED, "ship", "all")


def _ship(args: list[str]) -> None:
    from pathlib import Path

    from training.pipeline import ship

    kv = dict(a[2:].split("=", 1) for a in args if a.startswith("--") and "=" in a)
    ship(*(Path(kv.get(k, d)).resolve() for k, d in (("frontal_run", "runs/branch_frontal_cpu"),
                                                       ("lateral_run", "runs/branch_lateral_cpu"),
                                                       ("joint_run", "runs/joint"))),
         kv.get("preset", "cpu"), Path(kv["eval_report"]).resolve() if "eval_report" in kv else None)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in STAGES:
        print(__doc__)
        print("stages:", ", ".join(STAGES))
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    stage, args = argv[0], argv[1:]
    if stage in CONFIGURED:
        from training.config import parse_overrides

        module, config, fn = CONFIGURED[stage]
        mod = importlib.import_module(module)
        getattr(mod, fn)(parse_overrides(getattr(mod, config), args))
    elif stage == "ship":
        _ship(args)
    else:
        from training.pipeline import run_all

        run_all(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
