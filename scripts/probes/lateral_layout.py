"""Probe: what each reading of the lateral view gives the ridge heads, in either lateral layout (not a stage).

``view_floor.py`` read exact outlines at 960 rows. This probe reads what the shipped heads read: the
128 px network inputs' descriptors, coverage profiles and outline readings, as ``extract-features``
wrote them, through the standardized ridge ``train-joint`` fits (``training.train._gram`` /
``_solve_ridge``, the penalty per training row chosen on the synthetic test split). Two features
files of the same bodies: ``--features`` from lateral masks of the paper's layout (DESIGN.md: the arms
and the right leg removed), ``--whole_features`` from the whole body's side silhouette
(``python -m training render --lateral_layout=whole``, its own lateral branch; the frontal columns
are the same). One set of normal equations holds both, so every variant is a choice of columns:
the lateral descriptor and profiles of either layout, or the profiles alone.

Scored as ``evaluate`` scores the clean masks: the real-world bodies, mean vertex error in mm at 1.70 m
against their exact vertices (the PCA floor included); also 2000 bodies of the synthetic test split
(``--synthetic``), which choose each variant's penalty.

    .venv/bin/python scripts/probes/lateral_layout.py --features runs/v11/features/features.npz \\
        --whole_features runs/v14/features/features.npz --population data/v7/space/population.npz \\
        > runs/v14/lateral_layout.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from shapemask_studio.core.body_space import BodySpace, vertex_error_mm  # noqa: E402
from training.dataset import oversampled  # noqa: E402
from training.train import _gram, _solve_ridge  # noqa: E402

#: The columns, in the order of the one matrix: (name, features file, keys joined side by side)
BLOCKS = (("front", "paper", ("front",)), ("front_mirror", "paper", ("front_mirror",)),
          ("front_profile", "paper", ("front_profile", "front_outline")),
          ("lateral_paper", "paper", ("lateral",)), ("lateral_paper_profile", "paper", ("lateral_profile", "lateral_outline")),
          ("lateral_whole", "whole", ("lateral",)), ("lateral_whole_profile", "whole", ("lateral_profile", "lateral_outline")))
FRONT = ("front", "front_mirror", "front_profile")
VARIANTS = {
    "joint, paper layout (as shipped: lateral descriptor and profiles)": FRONT + ("lateral_paper", "lateral_paper_profile"),
    "joint, whole layout (lateral descriptor and profiles)": FRONT + ("lateral_whole", "lateral_whole_profile"),
    "joint, paper layout, lateral profiles only": FRONT + ("lateral_paper_profile",),
    "joint, whole layout, lateral profiles only": FRONT + ("lateral_whole_profile",),
    "frontal": FRONT,
    "lateral, paper layout (descriptor and profiles)": ("lateral_paper", "lateral_paper_profile"),
    "lateral, whole layout (descriptor and profiles)": ("lateral_whole", "lateral_whole_profile"),
    "lateral, paper layout, profiles only": ("lateral_paper_profile",),
    "lateral, whole layout, profiles only": ("lateral_whole_profile",),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--features", default="runs/v11/features/features.npz")
    ap.add_argument("--whole_features", default="runs/v14/features/features.npz")
    ap.add_argument("--population", default="data/v7/space/population.npz")
    ap.add_argument("--ridge", default="0.003,0.0125,0.05", help="penalties per training row")
    ap.add_argument("--oversample_base", type=int, default=3)
    ap.add_argument("--synthetic", type=int, default=2000, help="synthetic test bodies that choose the penalty")
    args = ap.parse_args()
    torch.set_num_threads(2)
    t0 = time.time()
    space = BodySpace.load()
    files = {"paper": np.load(REPO / args.features), "whole": np.load(REPO / args.whole_features)}
    for split in ("train", "test", "realworld"):
        a, b = (files[k][f"{split}_target"] for k in ("paper", "whole"))
        if a.shape != b.shape or not np.allclose(a, b, atol=1e-5):
            raise SystemExit(f"the two features files hold other {split} rows: extract both from the same bodies")
    layouts = {k: str(f["lateral_layout"]) if "lateral_layout" in f.files else "paper" for k, f in files.items()}
    if layouts != {"paper": "paper", "whole": "whole"}:
        raise SystemExit(f"--features must be of the paper layout and --whole_features of the whole one: {layouts}")

    widths, start = {}, {}
    s = 0
    for name, src, keys in BLOCKS:
        widths[name] = sum(files[src][f"test_{k}"].shape[1] for k in keys)
        start[name], s = s, s + widths[name]

    def columns(split: str) -> np.ndarray:
        return np.concatenate([np.asarray(files[src][f"{split}_{k}"], np.float32) for _, src, keys in BLOCKS
                               for k in keys], axis=1)

    x = columns("train")  # (229k, ~6300) float32: 5.8 GB, standardized in place
    shift, scale = x.mean(0), np.maximum(x.std(0), 1e-3)
    x -= shift
    x /= scale
    x = torch.from_numpy(x)
    y = torch.from_numpy(files["paper"]["train_target"].astype(np.float32))
    rows = torch.from_numpy(oversampled(files["paper"]["train_base"], args.oversample_base))
    xtx, xty = _gram(x, y, rows)
    del x
    print(f"normal equations of {s} columns ({time.time() - t0:.0f} s)", file=sys.stderr)

    pop = np.load(REPO / args.population)
    # a seeded sample of the synthetic test split (as ``evaluate`` scores 2000): all 28,657 bodies' vertices
    # would take 4.7 GB a solve
    n_test = len(files["paper"]["test_target"])
    pick = np.sort(np.random.default_rng(0).choice(n_test, min(args.synthetic, n_test), replace=False))
    target = {"test": files["paper"]["test_target"][pick], "realworld": files["paper"]["realworld_target"]}
    true_v = {"realworld": pop["realworld_vertices"][: len(target["realworld"])],
              "test": space.to_vertices(target["test"] * space.sigma)}
    inputs = {"test": torch.from_numpy((columns("test")[pick] - shift) / scale),
              "realworld": torch.from_numpy((columns("realworld") - shift) / scale)}
    report = {"rows": {"train_weighted": int(len(rows)), **{k: len(v) for k, v in target.items()}},
              "penalties_per_row": [float(r) for r in args.ridge.split(",")], "variants": {}}
    for label, names in VARIANTS.items():
        c = torch.cat([torch.arange(start[k], start[k] + widths[k]) for k in names])
        best = None
        for lam in report["penalties_per_row"]:
            w, b = _solve_ridge(xtx, xty, lam * len(rows), c)
            mm = {split: float(vertex_error_mm(space.to_vertices((v[:, c] @ w.T + b).numpy() * space.sigma),
                                               true_v[split]).mean()) for split, v in inputs.items()}
            if best is None or mm["test"] < best["synthetic_test_mm"]:  # the penalty is chosen on synthetic test
                best = {"penalty_per_row": lam, "synthetic_test_mm": round(mm["test"], 3),
                        "realworld_clean_mm": round(mm["realworld"], 3), "columns": int(len(c))}
        report["variants"][label] = best
        print(f"{label}: {best}", file=sys.stderr)
    report["seconds"] = round(time.time() - t0, 1)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
