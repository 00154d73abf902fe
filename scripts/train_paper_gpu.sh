#!/usr/bin/env bash
# The paper's exact preset (stride-1 networks at 128x128) on one GPU.
#
#   scripts/train_paper_gpu.sh            # needs data/augment/bodies.npz and data/space/population.npz
#                                         # (and data/space/detail.npz: masks with detail, as the cpu preset's)
#
# Renders the dataset if it is missing (all cores), trains both branches with the
# `paper` preset one after the other on the GPU, then the joint head, exports the
# weights to runs/paper/weights and evaluates them (runs/paper/eval). It ships
# nothing: compare runs/paper/eval/tables.md with resources/MODEL_CARD.md and ship
# with `python -m training ship --frontal_run=runs/paper/branch_frontal_paper
# --lateral_run=runs/paper/branch_lateral_paper --joint_run=runs/paper/joint --preset=paper
# --eval_report=runs/paper/eval/report.json`
# only if it is better. Cut off, run it again: the branches resume from their run directories, a
# features file of the same branches is kept, and the joint head goes on after its last epoch saved. The
# dataset is the default render
# (the whole side silhouette, as the shipped cpu weights read), so the two compare.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
py="${PYTHON:-.venv/bin/python}"
"$py" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA device: this script is for a GPU machine')"
if [[ ! -f data/dataset/meta.npz ]]; then
    "$py" -m training render --threads="$(nproc)"
fi
for view in frontal lateral; do
    "$py" -m training train-branch --view=$view --preset=paper --epochs=30 --batch=128 --workers=8 --threads=8 \
        --run_dir=runs/paper/branch_${view}_paper
done
"$py" -m training extract-features --frontal_run=runs/paper/branch_frontal_paper \
    --lateral_run=runs/paper/branch_lateral_paper --out=runs/paper/features/features.npz --threads=8
"$py" -m training train-joint --features=runs/paper/features/features.npz --run_dir=runs/paper/joint \
    --linear=false --residual=0 --profiles=false --outline=false --front_mirror=false --epochs=100
"$py" - <<'PY'
from pathlib import Path
from training.train import export_weights
export_weights(Path("runs/paper/branch_frontal_paper"), Path("runs/paper/branch_lateral_paper"),
               Path("runs/paper/joint"), Path("runs/paper/weights"), "paper")
PY
"$py" -m training evaluate --weights=runs/paper/weights --out_dir=runs/paper/eval --figures_dir=runs/paper/eval
