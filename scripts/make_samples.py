"""Write ``resources/samples/``: held-out real-world bodies' masks, for the tests and the README's first run.

``realworld_samples.npz``: ``front``, ``lateral`` (n, H, ceil(W / 8)) uint8, bit-packed bool masks of the
last ``--count`` real-world bodies (population order), rendered at ``--rows`` body rows and padded to
one shape ``shape`` (H, W); ``vertices`` (n, N, 3) float16 (normalized frame) and ``realworld_index``.
``front_<i>.png``, ``lateral_<i>.png``: the first two of them, uncropped, white body on black.

The lateral masks are drawn in the lateral layout of the weights they go with (``--lateral_layout``,
``core.masks.LATERAL_LAYOUTS``): the samples must be masks the shipped networks read.

    .venv/bin/python scripts/make_samples.py --population data/v7/space/population.npz --lateral_layout whole
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shapemask_studio.core.body_space import BodySpace  # noqa: E402
from shapemask_studio.core.masks import LATERAL_LAYOUTS, MaskRenderer  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--population", default="data/space/population.npz")
    ap.add_argument("--lateral_layout", default="paper", choices=LATERAL_LAYOUTS)
    ap.add_argument("--count", type=int, default=10)
    ap.add_argument("--rows", type=int, default=300)
    ap.add_argument("--out_dir", default="resources/samples")
    args = ap.parse_args()
    space = BodySpace.load()
    renderer = MaskRenderer(space.faces, space.parts, space.part_names, args.lateral_layout)
    pop = np.load(REPO / args.population)
    n_rw = len(pop["realworld_vertices"])
    index = np.arange(n_rw - args.count, n_rw)
    vertices = pop["realworld_vertices"][index].astype(np.float32)
    views = [renderer.render(v, args.rows) for v in vertices]
    h = max(m.shape[0] for pair in views for m in pair)
    w = max(m.shape[1] for pair in views for m in pair)

    def padded(m: np.ndarray) -> np.ndarray:
        return np.pad(m, ((0, h - m.shape[0]), (0, w - m.shape[1])))

    out = REPO / args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    packed = {name: np.packbits(np.stack([padded(pair[k]) for pair in views]), axis=-1)
              for k, name in enumerate(("front", "lateral"))}
    np.savez_compressed(out / "realworld_samples.npz", **packed, shape=np.array([h, w]),
                        vertices=vertices.astype(np.float16), realworld_index=index)
    for i in range(2):
        for k, name in enumerate(("front", "lateral")):
            cv2.imwrite(str(out / f"{name}_{i}.png"), views[i][k].astype(np.uint8) * 255)
    print(f"{args.count} real-world bodies ({index[0]}-{index[-1]}), {args.lateral_layout} lateral layout, "
          f"masks {h}x{w} -> {out}")


if __name__ == "__main__":
    main()
