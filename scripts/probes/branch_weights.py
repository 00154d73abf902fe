"""Probe helper (not a pipeline stage): a weights folder whose branches are these branch runs' networks.

The files are the shipped ones (``--weights``) with each branch's trained layers replaced by a run's
(``--frontal_run``, ``--lateral_run``: a ``train-branch`` run folder, e.g. one fine-tuned with
``--init`` and ``--hand_drawn_share``); the readouts and the joint head stay as shipped, so they were
fitted to the shipped branches' descriptors, not these. For probes that read the descriptors
(``hand_drawn_floor.py --weights OUT --raw``), never for shipping (``python -m training ship`` does that).

    .venv/bin/python scripts/probes/branch_weights.py --frontal_run runs/ft_frontal --lateral_run runs/ft_lateral \\
        --out runs/ft_weights
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default="resources/weights")
    ap.add_argument("--frontal_run", default="")
    ap.add_argument("--lateral_run", default="")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    src, out = Path(args.weights), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src / "joint.pt", out / "joint.pt")
    for view, run in (("frontal", args.frontal_run), ("lateral", args.lateral_run)):
        shipped = torch.load(src / f"{view}.pt", weights_only=True)
        if run:
            ck = torch.load(Path(run) / "ckpt.pt", weights_only=True)
            if ck["config"]["view"] != view:
                raise SystemExit(f"{run} trained a {ck['config']['view']} branch, not a {view} one")
            trained = {k: v for k, v in ck["model"].items() if not k.startswith("readout")}
            missing = set(trained) ^ {k for k in shipped["state_dict"] if not k.startswith("readout")}
            if missing:
                raise SystemExit(f"{run}'s network is not the shipped {view} branch's: {sorted(missing)[:5]}")
            shipped["state_dict"] = {**shipped["state_dict"], **trained}
            shipped["step"], shipped["probe_run"] = int(ck["step"]), str(run)
        torch.save(shipped, out / f"{view}.pt")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
