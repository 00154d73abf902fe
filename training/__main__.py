"""``python -m training <stage> [--key=value ...]``; ``python -m training all --preset smoke|full``."""

from __future__ import annotations

import sys

STAGES = ("space", "augment", "render", "train-branch", "extract-features", "train-joint", "evaluate", "ship", "all")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in STAGES:
        print(__doc__)
        print("stages:", ", ".join(STAGES))
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    stage, args = argv[0], argv[1:]
    from training.config import parse_overrides

    if stage == "space":
        from training.space import SpaceConfig, run

        run(parse_overrides(SpaceConfig, args))
    elif stage == "augment":
        from training.augment.pipeline import AugmentConfig, run

        run(parse_overrides(AugmentConfig, args))
    elif stage == "render":
        from training.dataset import RenderConfig, run

        run(parse_overrides(RenderConfig, args))
    elif stage == "train-branch":
        from training.train import BranchConfig, run_branch

        run_branch(parse_overrides(BranchConfig, args))
    elif stage == "extract-features":
        from training.train import FeatureConfig, run_features

        run_features(parse_overrides(FeatureConfig, args))
    elif stage == "train-joint":
        from training.train import JointConfig, run_joint

        run_joint(parse_overrides(JointConfig, args))
    elif stage == "evaluate":
        from training.evaluate import EvalConfig, run

        run(parse_overrides(EvalConfig, args))
    elif stage == "ship":
        from pathlib import Path

        from training.pipeline import ship

        kv = dict(a[2:].split("=", 1) for a in args if a.startswith("--") and "=" in a)
        ship(*(Path(kv.get(k, d)).resolve() for k, d in (("frontal_run", "runs/branch_frontal_cpu"),
                                                           ("lateral_run", "runs/branch_lateral_cpu"),
                                                           ("joint_run", "runs/joint"))),
             kv.get("preset", "cpu"), Path(kv["eval_report"]).resolve() if "eval_report" in kv else None)
    elif stage == "all":
        from training.pipeline import run_all

        run_all(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
