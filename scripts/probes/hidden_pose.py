"""Probe (not a pipeline stage): how much of a body does the pose jitter move where no mask shows it?

The population's bodies carry a small pose jitter (``SpaceConfig.pose_jitter_deg``,
2 deg at the shoulders, hips and neck). The lateral mask has no arms and no right
leg (the paper's layout), and a frontal mask cannot see a limb swing forwards or
backwards. So the flexion of the arms and of the right leg shows in neither mask,
except through second-order cues (a foot's pitch, the skin near the joint).

For fresh bodies drawn exactly as the real-world ones are, this probe builds the
*visible-only* body: the same body and jitter without the flexion component of
those three bones (the rotation axis that swings the part front-back with the
least motion in the frontal plane). Its
distance to the whole body is what a net blind to the flexion would lose even if
it read everything else perfectly. It then runs the shipped nets on the bodies'
clean masks and splits each net's error into the part along that hidden
displacement and the rest.

    .venv/bin/python scripts/probes/hidden_pose.py [--bodies 512] [--seed 7]

Needs the ``train`` extra (anny). Prints one JSON object (see resources/MODEL_CARD.md).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from shapemask_studio.core.body_space import MM_PER_UNIT, PART_NAMES, normalize_vertices  # noqa: E402
from shapemask_studio.core.inference import Predictor  # noqa: E402
from training.perturb import rendered_inputs  # noqa: E402
from training.space import POSE_JITTER_BONES, PopulationSampler, SpaceConfig, vertex_parts  # noqa: E402

#: The jittered bones whose front-back swing neither mask shows, and the part each moves.
HIDDEN = {"upperarm01.L": "arm_l", "upperarm01.R": "arm_r", "upperleg01.R": "leg_r"}


def flexion_axes(sampler: PopulationSampler, parts: np.ndarray, test_deg: float = 3.0) -> dict[str, np.ndarray]:
    """Per hidden bone, the unit rotation axis (bone parameter frame) that swings its part front-back (Y)
    with the least motion in the frontal (X-Z) plane, from three small single-axis rotations of one body.

    With ``Y`` and ``B`` the Gram matrices of the three rotations' Y and X-Z displacements, it is the
    smallest generalized eigenvector of ``B u = l Y u`` in the span where ``Y`` is not zero."""
    from scipy.linalg import eigh

    ph, lc, rotvecs = sampler.draw(1)
    zero = {b: torch.zeros_like(v) for b, v in rotvecs.items()}
    base = sampler.run(ph, lc, zero)["vertices"].numpy()[0]
    axes = {}
    for bone, part in HIDDEN.items():
        sel = parts == PART_NAMES.index(part)
        d = []
        for i in range(3):
            pose = {b: v.clone() for b, v in zero.items()}
            pose[bone][0, i] = math.radians(test_deg)
            d.append(sampler.run(ph, lc, pose)["vertices"].numpy()[0][sel] - base[sel])
        d = np.stack(d)  # (3, n, 3)
        y = d[..., 1].reshape(3, -1)
        xz = d[..., [0, 2]].reshape(3, -1)
        gram_y, gram_xz = y @ y.T, xz @ xz.T
        w, v = np.linalg.eigh(gram_y)
        span = v[:, w > 1e-6 * w.max()]
        _, u = eigh(span.T @ gram_xz @ span, span.T @ gram_y @ span)
        axis = span @ u[:, 0]
        axes[bone] = axis / np.linalg.norm(axis)
    return axes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bodies", type=int, default=512)
    ap.add_argument("--seed", type=int, default=7, help="not the population's (0): fresh bodies")
    ap.add_argument("--weights", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    sampler = PopulationSampler(SpaceConfig(), seed=args.seed)
    assert set(HIDDEN) <= set(POSE_JITTER_BONES)
    parts = vertex_parts(sampler.model)
    axes = flexion_axes(sampler, parts)

    ph, lc, rotvecs = sampler.draw(args.bodies)
    visible = dict(rotvecs)
    for bone, axis in axes.items():
        u = torch.as_tensor(axis)
        visible[bone] = rotvecs[bone] - (rotvecs[bone] @ u)[:, None] * u[None]
    whole, _, _ = normalize_vertices(sampler.run(ph, lc, rotvecs)["vertices"].numpy())
    seen, _, _ = normalize_vertices(sampler.run(ph, lc, visible)["vertices"].numpy())

    def per_part(e):
        return {p: round(float(e[:, parts == i].mean()), 2) for i, p in enumerate(PART_NAMES)}

    hidden_e = np.linalg.norm(whole - seen, axis=-1) * MM_PER_UNIT
    report = {"bodies": args.bodies, "seed": args.seed, "pose_jitter_deg": SpaceConfig().pose_jitter_deg,
              "hidden_flexion_mm": {"mean_vertex_error": round(float(hidden_e.mean()), 2),
                                    "per_part": per_part(hidden_e)}}

    predictor = Predictor.load(args.weights)
    if len(predictor.space.mean) != len(parts):
        raise SystemExit("the weights' body space has another topology than anny's")
    fronts, laterals = rendered_inputs(predictor.renderer, whole)
    h = (seen - whole).reshape(len(whole), -1)
    n_vertices = whole.shape[1]
    for net in ("frontal", "lateral", "joint"):
        coeffs, _ = predictor.predict_inputs(fronts if net != "lateral" else None,
                                             laterals if net != "frontal" else None, net)
        pred = predictor.space.to_vertices(coeffs)
        err = np.linalg.norm(pred - whole, axis=-1) * MM_PER_UNIT
        a = (pred - whole).reshape(len(whole), -1)
        # pred - whole = along * (seen - whole) + rest: along 1 means the net is blind to the flexion, 0 that it sees it.
        along = (a * h).sum(1) / np.maximum((h * h).sum(1), 1e-12)
        rest = a - along[:, None] * h

        def rms(x):
            return float(np.mean(np.sqrt((x ** 2).sum(1) / n_vertices)) * MM_PER_UNIT)

        report[net] = {"mean_vertex_error": round(float(err.mean()), 2),
                       "vs_visible_only_body": round(float((np.linalg.norm(pred - seen, axis=-1) * MM_PER_UNIT).mean()), 2),
                       "per_part": per_part(err),
                       "share_of_flexion_missed": round(float(along.mean()), 3),
                       "rms_error": round(rms(a), 2), "rms_hidden_flexion": round(rms(h), 2),
                       "rms_error_apart_from_flexion": round(rms(rest), 2)}
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
