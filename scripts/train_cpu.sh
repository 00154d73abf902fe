#!/usr/bin/env bash
# The shipped CPU preset after the `space` and `augment` stages, stage by stage,
# each logged under runs/logs/; every stage resumes where a cut-off run stopped.
#
#   BODIES=data/augment/bodies.npz scripts/train_cpu.sh
#
# Same as `python -m training all --preset full --from=render`, with the bodies
# file as a parameter. The render stage adds a real body's detail to every
# body-space body from data/space/detail.npz (written by `space`; for data made
# before it, `python -m training space --detail_only=true`). Both branches train
# side by side, one core each.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
py="${PYTHON:-.venv/bin/python}"
bodies="${BODIES:-data/augment/bodies.npz}"
epochs="${EPOCHS:-4.3223}"  # 8100 steps of batch 64 over the ~120k samples an epoch lists
minutes="${MAX_MINUTES:-0}"  # 0: no limit; a cut-off run resumes from its checkpoint
mkdir -p runs/logs
log() { echo "$(date -u +%H:%M:%S) $*" | tee -a runs/logs/train_cpu.log; }
log "render from $bodies"
"$py" -m training render --bodies="$bodies" > runs/logs/render.log 2>&1
log "branches ($epochs epochs)"
pids=()
for view in frontal lateral; do
    "$py" -m training train-branch --view=$view --epochs="$epochs" --threads=1 --workers=0 \
        --max_minutes="$minutes" > runs/logs/branch_$view.log 2>&1 &
    pids+=($!)
done
# Each branch's own status (a bare `wait` returns 0): a failed branch, or one stopped by MAX_MINUTES
# (exit 75; run the script again to resume), stops here, before anything is exported or shipped; the
# other branch is waited for first (left running, it would meet the next run of this script).
failed=0
for pid in "${pids[@]}"; do
    wait "$pid" || failed=1
done
if (( failed )); then
    log "a branch did not finish (see runs/logs/branch_*.log); run this script again to resume"
    exit 1
fi
log "features"
"$py" -m training extract-features > runs/logs/features.log 2>&1
log "joint head"
"$py" -m training train-joint > runs/logs/joint.log 2>&1
log "export + evaluate"
"$py" - <<'PY'
from pathlib import Path
from training.train import export_weights
export_weights(Path("runs/branch_frontal_cpu"), Path("runs/branch_lateral_cpu"), Path("runs/joint"),
               Path("runs/weights"), "cpu")
PY
"$py" -m training evaluate --weights=runs/weights > runs/logs/evaluate.log 2>&1
log "ship"
"$py" -m training ship --eval_report=runs/eval/report.json >> runs/logs/train_cpu.log 2>&1
log "done"
