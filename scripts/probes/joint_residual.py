"""Probe: a small MLP that corrects the shipped ridge joint head (not a stage).

``view_floor.py`` found that with the whole side silhouette (v14's lateral layout) a ridge reading of
exact outlines leaves 0.8 mm to a nonlinear one (5.07 -> 4.31 mm), where under the paper's layout
the MLP gained 0.03-0.1: in the whole silhouette the limbs overlap, and where they do the outline is
no longer linear in the body. This probe asks whether the same holds for the shipped head's inputs.

It reads an ``extract-features`` file and a ridge ``train-joint`` run (its standardization and weights),
and trains the residual MLP on it as ``train-joint`` does (``JointArgs.residual``, ``training.train
._train_residual``: the ridge fixed, the squared vertex error, AdamW with cosine decay, the training rows
oversampled as the ridge's), with this probe's width, epochs and rates. Each epoch is scored on
``--synthetic`` bodies of the synthetic test split (which choose the epoch reported) and on the real-world
bodies' clean masks against their exact vertices, as ``evaluate`` scores them.

    .venv/bin/python scripts/probes/joint_residual.py --features runs/v14/features/features.npz \\
        --ridge_run runs/v14/ridge --out runs/v15/residual.json
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from shapemask_studio.core.body_space import BodySpace, vertex_error_mm  # noqa: E402
from shapemask_studio.core.nets import JointArgs, JointMaskNet  # noqa: E402
from training.dataset import oversampled  # noqa: E402
from training.train import JointConfig, _train_residual, joint_inputs  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--features", default="runs/v14/features/features.npz")
    ap.add_argument("--ridge_run", default="runs/v14/ridge")
    ap.add_argument("--population", default="data/v7/space/population.npz")
    ap.add_argument("--hidden", type=int, default=512)
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--weight_decay", type=float, default=1e-4)
    ap.add_argument("--dropout", type=float, default=0.1)
    ap.add_argument("--synthetic", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    t0 = time.time()
    space = BodySpace.load()
    ck = torch.load(REPO / args.ridge_run / "ckpt.pt", weights_only=True)
    ridge_args = JointArgs(**ck["args"])
    if not ridge_args.linear or ridge_args.residual:
        raise SystemExit(f"{args.ridge_run} is not a ridge head alone (train-joint --residual=0)")
    head = JointMaskNet(JointArgs(**{**ck["args"], "residual": args.hidden, "dropout": args.dropout}))
    head.load_state_dict({**head.state_dict(), **ck["model"]})  # the ridge's layer and standardization
    f = np.load(REPO / args.features)
    pop = np.load(REPO / args.population)

    def standardized(split: str, pick: np.ndarray | None = None) -> torch.Tensor:
        with torch.no_grad():
            x = head.inputs(*joint_inputs(f, split, head.args))
        return x if pick is None else x[pick]

    z = standardized("train")
    y = torch.from_numpy(f["train_target"])
    rows = torch.from_numpy(oversampled(f["train_base"], ck["config"].get("oversample_base", 3)))
    pick = np.sort(np.random.default_rng(0).choice(len(f["test_target"]), args.synthetic, replace=False))
    scored = {"test": standardized("test", pick), "realworld": standardized("realworld")}
    true_v = {"test": space.to_vertices(f["test_target"][pick] * space.sigma),
              "realworld": pop["realworld_vertices"][: len(scored["realworld"])]}
    print(f"inputs ready ({time.time() - t0:.0f} s): train {tuple(z.shape)}", file=sys.stderr)

    def score(split: str, residual: bool = True) -> float:
        head.eval()
        with torch.no_grad():
            w = head.fc(scored[split]) + (head.res(scored[split]) if residual else 0)
        return float(vertex_error_mm(space.to_vertices(w.numpy() * space.sigma), true_v[split]).mean())

    report = {"config": vars(args), "ridge": {"synthetic_test_mm": score("test", False),
                                              "realworld_clean_mm": score("realworld", False)}, "epochs": []}
    print(f"ridge: {report['ridge']}", file=sys.stderr)

    def validate() -> float:  # each epoch: both scores into the report; the synthetic one into the log
        rec = {"epoch": len(report["epochs"]) + 1, "synthetic_test_mm": score("test"),
               "realworld_clean_mm": score("realworld"), "seconds": round(time.time() - t0)}
        report["epochs"].append(rec)
        print(rec, file=sys.stderr)
        return rec["synthetic_test_mm"]

    cfg = JointConfig(residual=args.hidden, residual_epochs=args.epochs, residual_lr=args.lr,
                      residual_dropout=args.dropout, weight_decay=args.weight_decay, batch=args.batch)
    log = io.StringIO()
    writer = csv.DictWriter(log, ["step", "train_loss", "val_mm"])
    writer.writeheader()
    sigma2 = torch.as_tensor(space.sigma, dtype=torch.float32) ** 2
    _train_residual(head, cfg, z, y, rows, sigma2, validate, writer, log)
    for rec, row in zip(report["epochs"], list(csv.DictReader(io.StringIO(log.getvalue())))):
        rec["train_loss"] = float(row["train_loss"])
    report["best_by_synthetic"] = min(report["epochs"], key=lambda r: r["synthetic_test_mm"])
    text = json.dumps(report, indent=2)
    if args.out:
        Path(REPO / args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(REPO / args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
