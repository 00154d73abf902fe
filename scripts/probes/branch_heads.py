"""Probe (not a pipeline stage): a branch's own 50-output head on clean and hand-drawn-like masks.

Scores each branch's trained head (the layer ``train-branch`` trains, not the readout the joint stage fits)
on the first ``--bodies`` bodies of the synthetic test split, on clean masks and on the same masks through
the evaluation's hand-drawn-like route (``training.perturb.HAND_DRAWN``, seeded): mean vertex error in mm at
1.70 m, as ``train-branch`` validates. The branches are the shipped ones (``resources/weights``) or a
``train-branch`` run's (``--frontal_run``, ``--lateral_run``), so a fine-tune can be set beside them.

    .venv/bin/python scripts/probes/branch_heads.py [--frontal_run runs/ft_frontal] [--lateral_run runs/ft_lateral]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from shapemask_studio.core.body_space import BodySpace  # noqa: E402
from shapemask_studio.core.nets import Branch, branch_args  # noqa: E402
from training.dataset import MaskDataset  # noqa: E402
from training.train import VIEW_OF, _init_state, evaluate_branch  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/dataset")
    ap.add_argument("--weights", default="resources/weights")
    ap.add_argument("--frontal_run", default="")
    ap.add_argument("--lateral_run", default="")
    ap.add_argument("--bodies", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    space = BodySpace.load()
    report = {"bodies": args.bodies, "seed": args.seed}
    for view, run in (("frontal", args.frontal_run), ("lateral", args.lateral_run)):
        model = Branch(branch_args("cpu", VIEW_OF[view]))
        if run:
            model.load_state_dict(torch.load(ROOT / run / "ckpt.pt", weights_only=True)["model"])
        else:
            model.load_state_dict(_init_state(ROOT / args.weights / f"{view}.pt", model.args, view))
        report[view] = {"from": run or f"{args.weights}/{view}.pt"}
        for route, hand in (("clean", False), ("hand_drawn", True)):
            ds = MaskDataset(ROOT / args.data, 1, views=(VIEW_OF[view],), perturb=args.seed if hand else None,
                             sigma=space.sigma, limit=args.bodies, hand_drawn_share=1.0 if hand else 0.0)
            report[view][f"{route}_mm"] = round(evaluate_branch(model, ds, space, "cpu"), 3)
        print(view, report[view], file=sys.stderr, flush=True)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
