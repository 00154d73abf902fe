#!/usr/bin/env bash
# Set up this clone on a fresh machine; safe to run again (it only adds what is missing).
#
#   scripts/setup.sh [--test] [--train]
#
#   (always)  .venv in the repo root with torch==2.13.0 (the CPU wheel on this
#             disk, installed first so that no CUDA build is pulled) and the
#             package, editable; as root, the Debian libraries Qt's xcb plugin
#             and VTK need
#   --test    also the [test] extra, and xvfb + xauth for the GUI tests
#   --train   also the [train] extra (anny, scikit-learn)
#
# Environment: PYTHON (default python3) builds the venv.
set -euo pipefail

usage() { sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'; }

want_test=0
want_train=0
for arg in "$@"; do
    case "$arg" in
        --test) want_test=1 ;;
        --train) want_train=1 ;;
        -h | --help) usage; exit 0 ;;
        *) echo "setup.sh: unknown option $arg" >&2; usage >&2; exit 2 ;;
    esac
done

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
log() { echo "setup.sh: $*"; }

# ------------------------------------------------------------ Debian packages
# Qt's xcb platform plugin and VTK's OpenGL need these on a bare Debian; a
# desktop already has them.
apt_pkgs=(
    libxcb-icccm4 libxcb-keysyms1 libxcb-image0 libxcb-render-util0 libxcb-xinerama0
    libxcb-shape0 libxcb-randr0 libxcb-xkb1 libxkbcommon-x11-0 libxcb-cursor0
    libegl1 libgl1 libglx-mesa0 libdbus-1-3 libfontconfig1
)
if [[ $want_test == 1 ]]; then
    apt_pkgs+=(xvfb xauth assimp-utils)  # (assimp: the test that the OBJ reads in Assimp, as many 3D tools import)
fi

is_installed() {
    [[ "$(dpkg-query -W -f='${Status}' "$1" 2>/dev/null)" == "install ok installed" ]]
}

if command -v dpkg-query >/dev/null 2>&1; then
    missing=()
    for p in "${apt_pkgs[@]}"; do
        is_installed "$p" || missing+=("$p")
    done
    if ((${#missing[@]})); then
        if [[ $(id -u) == 0 ]] && command -v apt-get >/dev/null 2>&1; then
            export DEBIAN_FRONTEND=noninteractive
            log "apt-get update (missing: ${missing[*]})"
            apt-get update -qq </dev/null
            installable=()
            for p in "${missing[@]}"; do
                candidate="$(apt-cache policy "$p" 2>/dev/null | awk '/Candidate:/ {print $2}')"
                if [[ -n "$candidate" && "$candidate" != "(none)" ]]; then
                    installable+=("$p")
                else
                    log "warning: Debian package $p is not available here; skipping it"
                fi
            done
            if ((${#installable[@]})); then
                log "apt-get install ${installable[*]}"
                apt-get install -y -qq --no-install-recommends "${installable[@]}" </dev/null
            fi
        else
            log "warning: missing Debian packages (run as root to install): ${missing[*]}"
        fi
    fi
else
    log "not a Debian system: install Xvfb and Qt's xcb libraries yourself"
fi

# ------------------------------------------------------------ Python
py="${PYTHON:-python3}"
venv="$root/.venv"
if [[ ! -x "$venv/bin/python" ]] || ! "$venv/bin/python" -c 'import sys' >/dev/null 2>&1; then
    log "creating $venv with $("$py" --version 2>&1)"
    "$py" -m venv --clear "$venv"
fi
vpy="$venv/bin/python"
pip=("$vpy" -m pip --no-input --disable-pip-version-check)

# torch first and pinned exactly: pip takes the CPU wheel that lies on this disk
# (find-links), and later requirements see it as satisfied instead of pulling
# a CUDA build.
torch_pin="2.13.0"
if ! "$vpy" -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '$torch_pin')" >/dev/null 2>&1; then
    log "pip install torch==$torch_pin"
    "${pip[@]}" install "torch==$torch_pin"
fi

extras=()
[[ $want_test == 1 ]] && extras+=(test)
[[ $want_train == 1 ]] && extras+=(train)
spec="."
if ((${#extras[@]})); then
    spec=".[$(IFS=,; echo "${extras[*]}")]"
fi

# Skip the (slow) resolve when nothing that decides it changed since last time.
stamp="$venv/.shapemask-setup"
want_stamp="$(cat pyproject.toml <(echo "$spec") | sha256sum | cut -d' ' -f1)"
if [[ -f "$stamp" && "$(cat "$stamp")" == "$want_stamp" ]] && "$vpy" -c 'import shapemask_studio' >/dev/null 2>&1; then
    log "python packages up to date ($spec)"
else
    log "pip install -e $spec"
    "${pip[@]}" install -e "$spec"
    echo "$want_stamp" >"$stamp"
fi

"$vpy" -c "import torch; assert not torch.version.cuda, 'a CUDA build of torch got in: ' + torch.__version__"
log "done: $("$vpy" -c 'import sys, torch; print(sys.version.split()[0], "torch", torch.__version__)')"
