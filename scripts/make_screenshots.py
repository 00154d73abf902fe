"""Re-make the README's four screenshots (``docs/screenshots``) with the shipped weights.

Each is ``shapemask-studio --screenshot`` at ``--size 1560x920``:

- ``two_views.png``: ``--front resources/samples/front_0.png --lateral resources/samples/lateral_0.png``;
- ``one_view_ghost.png``: ``--front resources/samples/front_1.png`` alone;
- ``scan_import.png``: ``--scan`` of a scan made here from a real-world sample body's mesh
  (``resources/samples/realworld_samples.npz``, body 3) at 1.70 m, in cm and Y-up, with a hole of 60 faces,
  a loose 4 cm box beside the right hand and a 2 cm ball beside the head (both dropped on import as pieces
  apart from the body);
- ``swap.png``: ``--front resources/samples/front_0.png --lateral resources/samples/lateral_0.png --b-front
  resources/samples/front_1.png --b-lateral resources/samples/lateral_1.png --swap lateral``.

Needs an X server (the 3D view is VTK's):

    xvfb-run -a -s "-screen 0 1600x1000x24" .venv/bin/python scripts/make_screenshots.py [--only scan_import]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SAMPLES = REPO / "resources" / "samples"
SIZE = "1560x920"
#: canonical axes (rows: X, Y, Z) in the scan file's axes: Y up, facing -Z (canonical -Y), +X the body's left
Y_UP = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])


def make_scan(path: Path, body: int = 3, seed: int = 0) -> None:
    """The scan of ``scan_import.png``: a sample body with a hole and two loose pieces, in cm, Y-up (OBJ)."""
    import trimesh

    from shapemask_studio.core.body_space import BodySpace
    from shapemask_studio.core.export import to_canonical

    space = BodySpace.load()
    v = to_canonical(np.load(SAMPLES / "realworld_samples.npz")["vertices"][body].astype(np.float64), 170.0)
    faces = space.faces.astype(np.int64)
    rng = np.random.default_rng(seed)
    torso = np.flatnonzero(space.part_mask("torso"))
    centre = v[rng.choice(torso)]
    near = np.argsort(np.linalg.norm(v[faces].mean(axis=1) - centre, axis=1))[:60]  # a 60-face hole
    faces = np.delete(faces, near, axis=0)
    arm = v[space.part_mask("arm_r")]
    hand = arm[np.argmin(arm[:, 2])]  # the right hand's lowest point
    box = trimesh.creation.box(extents=(0.04, 0.04, 0.04))
    box.apply_translation(hand + np.array([-0.14, 0.0, 0.10]))  # out to the side of the hand and above it
    head = v[space.part_mask("head")]
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.01)
    ball.apply_translation([head[:, 0].max() + 0.12, head[:, 1].mean(), head[:, 2].mean()])
    body_mesh = trimesh.Trimesh(v, faces, process=False)
    scan = trimesh.util.concatenate([body_mesh, box, ball])
    trimesh.Trimesh(np.asarray(scan.vertices) @ Y_UP * 100.0, scan.faces, process=False).export(str(path))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out_dir", default=str(REPO / "docs" / "screenshots"))
    ap.add_argument("--only", nargs="*", default=None, help="names (two_views, one_view_ghost, scan_import, swap)")
    args = ap.parse_args()
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="shapemask_shots_"))
    scan = tmp / "scan_cm_yup.obj"
    make_scan(scan)
    s = {i: (str(SAMPLES / f"front_{i}.png"), str(SAMPLES / f"lateral_{i}.png")) for i in (0, 1)}
    shots = {
        "two_views": ["--front", s[0][0], "--lateral", s[0][1]],
        "one_view_ghost": ["--front", s[1][0]],
        "scan_import": ["--scan", str(scan)],
        "swap": ["--front", s[0][0], "--lateral", s[0][1], "--b-front", s[1][0], "--b-lateral", s[1][1],
                 "--swap", "lateral"],
    }
    app = Path(sys.executable).with_name("shapemask-studio")
    for name, argv in shots.items():
        if args.only and name not in args.only:
            continue
        cmd = [str(app), *argv, "--screenshot", str(out / f"{name}.png"), "--size", SIZE]
        print(" ".join(cmd), flush=True)
        subprocess.run(cmd, check=True, cwd=REPO)


if __name__ == "__main__":
    main()
