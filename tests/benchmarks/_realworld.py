"""The options of the benchmarks that read the real-world test bodies (``bench_layouts.py``,
``bench_measurements.py``): how many, through the hand-drawn-like route or not, where their meshes are, where the
report goes. Imported from beside them (run as ``python tests/benchmarks/<script>.py``)."""

from __future__ import annotations

import argparse
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def realworld_parser(doc: str) -> argparse.ArgumentParser:
    """An argument parser with ``--bodies``, ``--hand-drawn``, ``--population`` and ``--out``; ``doc`` is the script's
    docstring (its --help)."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bodies", type=int, default=1000)
    ap.add_argument("--hand-drawn", action="store_true", help="masks through the hand-drawn-like route")
    ap.add_argument("--population", default=str(REPO / "data/space/population.npz"))
    ap.add_argument("--out", default="")
    return ap
