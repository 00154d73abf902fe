"""Probe (not a pipeline stage): JointMaskNet fine-tuned end to end with its own two trunks.

The staged nets (branches frozen, then the joint head) are the starting point;
the two trunks and the head are then trained together on the joint loss.
Nothing here is shipped: it answers whether a fine-tuning stage is worth
building (see resources/MODEL_CARD.md).

    # train (the previous session's run: 1620 steps, lr 1e-4, 27 min on 2 cores)
    .venv/bin/python scripts/probes/e2e_joint.py train --steps 1620 --lr 1e-4 --out runs/e2e_probe/e2e.pt
    # compare with the staged JointMaskNet on the same real-world masks, clean and hand-drawn
    .venv/bin/python scripts/probes/e2e_joint.py eval --model runs/e2e_probe/e2e.pt --bodies 1000

Needs the rendered dataset (`python -m training render`) and the staged run
directories (`runs/branch_{frontal,lateral}_cpu`, `runs/joint`), the joint head being the paper's three
layers over the two descriptors (the v7 head: `train-joint --linear=false --residual=0 --profiles=false --outline=false
--front_mirror=false`); it refuses another.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from shapemask_studio.core.body_space import MM_PER_UNIT, BodySpace  # noqa: E402
from shapemask_studio.core.nets import JointArgs, JointMaskNet  # noqa: E402
from training.dataset import MaskDataset  # noqa: E402
from training.perturb import HAND_DRAWN, make_input, network_input  # noqa: E402
from training.train import lr_at, load_branch, shape_loss  # noqa: E402


class EndToEnd(torch.nn.Module):
    def __init__(self, frontal, lateral, head):
        super().__init__()
        self.f, self.l, self.h = frontal, lateral, head

    def forward(self, front, lateral):
        return self.h(self.f.descriptor(front), self.l.descriptor(lateral))


def staged_model(runs: Path) -> EndToEnd:
    ck = torch.load(runs / "joint" / "ckpt.pt", weights_only=True)
    args = JointArgs(**ck["args"])
    if args.linear or args.profiles or args.front_mirror:
        # (a ridge head over the profiles, v10 on, has no hidden layers to fine-tune, and reads inputs this
        # probe's model does not make)
        raise SystemExit(f"{runs / 'joint'} holds a head this probe cannot drive ({args}): it fine-tunes the paper's "
                         "three layers over the two descriptors, as `train-joint --linear=false --residual=0 --profiles=false "
                         "--outline=false --front_mirror=false` trains them (the v7 head)")
    head = JointMaskNet(args)
    head.load_state_dict(ck["model"])
    return EndToEnd(load_branch(runs / "branch_frontal_cpu"), load_branch(runs / "branch_lateral_cpu"), head)


def _cl(x: torch.Tensor) -> torch.Tensor:
    return x.contiguous(memory_format=torch.channels_last)


@torch.no_grad()
def predict(model: EndToEnd, fronts: np.ndarray, laterals: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    model.eval()
    out = []
    with torch.autocast("cpu", dtype=torch.bfloat16):
        for s in range(0, len(fronts), 100):
            f = torch.from_numpy(fronts[s:s + 100])[:, None]
            lat = torch.from_numpy(laterals[s:s + 100])[:, None]
            out.append(model(_cl(f), _cl(lat)).float())
    return torch.cat(out).numpy() * sigma


def train(args) -> None:
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    space = BodySpace.load()
    sigma2 = torch.as_tensor(space.sigma) ** 2
    model = staged_model(ROOT / "runs")
    data = MaskDataset(ROOT / "data" / "dataset", 0, views=("front", "lateral"), perturb=7, sigma=space.sigma,
                       oversample_base=3)
    loader = torch.utils.data.DataLoader(data, batch_size=64, shuffle=True, drop_last=True, num_workers=0,
                                         generator=torch.Generator().manual_seed(0))
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    t0, step, running = time.time(), 0, None
    model.train()
    while step < args.steps:
        for a, b, y in loader:
            for g in opt.param_groups:
                g["lr"] = lr_at(step, args.steps, args.lr, 100)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                pred = model(_cl(a), _cl(b))
            loss = shape_loss(pred.float(), y, sigma2, 0.8)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            running = loss.item() if running is None else 0.98 * running + 0.02 * loss.item()
            if step % 100 == 0:
                print(step, f"{running:.4f}", f"{time.time() - t0:.0f}s", flush=True)
            if step >= args.steps:
                break
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    torch.save({"f": model.f.state_dict(), "l": model.l.state_dict(), "h": model.h.state_dict(),
                "steps": step, "lr": args.lr}, args.out)


def evaluate(args) -> None:
    torch.set_num_threads(args.threads)
    space = BodySpace.load()
    staged = staged_model(ROOT / "runs")
    tuned = staged_model(ROOT / "runs")
    ck = torch.load(args.model, weights_only=True)
    tuned.f.load_state_dict(ck["f"])
    tuned.l.load_state_dict(ck["l"])
    tuned.h.load_state_dict(ck["h"])
    ds = MaskDataset(ROOT / "data" / "dataset", 2, sigma=space.sigma, limit=args.bodies)
    truth = np.load(ROOT / "data" / "space" / "population.npz")["realworld_vertices"][:len(ds)]
    rng = np.random.default_rng(0)
    routes = {"clean": ([], []), "hand_drawn": ([], [])}
    for i in range(len(ds)):
        mf, ml = ds.mask(i, "front"), ds.mask(i, "lateral")
        routes["clean"][0].append(network_input(mf, "front"))
        routes["clean"][1].append(network_input(ml, "lateral"))
        routes["hand_drawn"][0].append(make_input(mf, "front", rng, HAND_DRAWN))
        routes["hand_drawn"][1].append(make_input(ml, "lateral", rng, HAND_DRAWN))
    report = {"bodies": len(ds), "model": str(args.model)}
    for route, (fs, ls) in routes.items():
        fs, ls = np.stack(fs).astype(np.float32), np.stack(ls).astype(np.float32)
        for name, model in (("staged", staged), ("end_to_end", tuned)):
            v = space.to_vertices(predict(model, fs, ls, space.sigma))
            err = np.linalg.norm(v - truth, axis=-1).mean(axis=1) * MM_PER_UNIT
            report[f"{route}/{name}"] = {"mean": round(float(err.mean()), 2), "median": round(float(np.median(err)), 2),
                                         "p95": round(float(np.percentile(err, 95)), 2)}
    print(json.dumps(report, indent=1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--steps", type=int, default=1620)
    t.add_argument("--lr", type=float, default=1e-4)
    t.add_argument("--threads", type=int, default=2)
    t.add_argument("--out", default=str(ROOT / "runs" / "e2e_probe" / "e2e.pt"))
    e = sub.add_parser("eval")
    e.add_argument("--model", default=str(ROOT / "runs" / "e2e_probe" / "e2e.pt"))
    e.add_argument("--bodies", type=int, default=1000)
    e.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    (train if args.cmd == "train" else evaluate)(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
