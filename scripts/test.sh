#!/usr/bin/env bash
# Run the test suite: the import contract (lint-imports), then pytest over tests/
# (benchmarks excluded) under Xvfb. Extra arguments go to pytest:
#
#   scripts/test.sh                     # everything
#   scripts/test.sh tests/core -k masks # a subset
#
# Uses .venv (scripts/setup.sh --test makes it) unless PYTHON is set. pytest's
# "no tests collected" (exit 5) counts as a failure.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

py="${PYTHON:-$root/.venv/bin/python}"
if [[ ! -x "$py" ]]; then
    echo "test.sh: no Python at $py: run scripts/setup.sh --test first" >&2
    exit 2
fi
bindir="$(dirname "$py")"

# pyvistaqt needs a real X server (Xvfb), not Qt's offscreen platform.
export QT_QPA_PLATFORM=xcb
export PYTHONDONTWRITEBYTECODE=1

echo "test.sh: lint-imports"
lint="$bindir/lint-imports"
[[ -x "$lint" ]] || lint="lint-imports"
"$lint"

# testpaths (pyproject) is tests/; the benchmarks are scripts, run by hand.
args=(-m pytest --ignore=tests/benchmarks "$@")

set +e
if [[ -n "${DISPLAY:-}" ]]; then
    echo "test.sh: pytest on DISPLAY=$DISPLAY"
    "$py" "${args[@]}"
elif command -v xvfb-run >/dev/null 2>&1; then
    echo "test.sh: pytest under xvfb-run"
    xvfb-run -a -s "-screen 0 1600x1200x24 -nolisten tcp" "$py" "${args[@]}"
else
    echo "test.sh: no DISPLAY and no xvfb-run: run scripts/setup.sh --test as root (Debian's xvfb)" >&2
    exit 2
fi
rc=$?
set -e

if [[ $rc == 5 ]]; then
    echo "test.sh: pytest collected no tests: failing" >&2
    exit 1
fi
exit "$rc"
