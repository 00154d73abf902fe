"""Probe (not a pipeline stage): how far do bodies standing square along the axes seem to lean or turn?

``core.scan_import`` stands a scan upright along its principal axis and turns it square to the line of its
shoulders and arms, where the body leans or is turned by :data:`STRAIGHTEN_MIN_DEG` or more from the file's axes.
A body's own build and pose tilt those lines a little even when it stands exactly along the axes: this probe
measures by how much, on body-space bodies (sampled at 1 sigma, and the ten real-world sample bodies) placed
exactly in the canonical frame, so that the threshold stays above what an aligned scan shows.

    .venv/bin/python scripts/probes/scan_straighten.py [--bodies 40] [--seed 0]

Prints one JSON object: the lean and the turn found, degrees (mean, p95, max).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from shapemask_studio.core import scan_import as si  # noqa: E402
from shapemask_studio.core.body_space import BodySpace  # noqa: E402
from shapemask_studio.core.export import to_canonical  # noqa: E402
from shapemask_studio.core.resources import resource_path  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bodies", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    space = BodySpace.load()
    bodies = [space.to_vertices(c) for c in space.sample(args.bodies, np.random.default_rng(args.seed), 1.0)]
    bodies += list(np.load(resource_path("samples", "realworld_samples.npz"))["vertices"])
    up = np.array([0.0, 0.0, 1.0])
    lean, turn = [], []
    for v in bodies:
        samples, _ = si.sample_surface(to_canonical(v, 175.0), space.faces, si.N_SAMPLES, seed=0)
        lean.append(si.straighten_up(samples, up)[1])
        turn.append(abs(si.square_axes(samples, up)[1]))

    def stats(a):
        a = np.asarray(a)
        return {"mean": round(float(a.mean()), 2), "p95": round(float(np.percentile(a, 95)), 2),
                "max": round(float(a.max()), 2)}

    print(json.dumps({"bodies": len(bodies), "lean_deg": stats(lean), "turn_deg": stats(turn),
                      "threshold_deg": si.STRAIGHTEN_MIN_DEG}, indent=1))


if __name__ == "__main__":
    main()
