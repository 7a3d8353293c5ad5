#!/bin/sh
# The container image's install steps, as one script: the Dockerfile's RUN lines call it, and
# tests/deploy/test_install_script.py runs it in a fresh virtual environment, so the recipe of the
# image is tested although no image can be built on the test machines.
#
#   deploy/install.sh [--stage deps|app|all] [--variant cpu|cuda] [--torch-index auto|pip-config|URL]
#                     [--src DIR] [--require-bundled-model] VENV
#
#   --stage deps   create VENV (if absent) and install the pinned dependencies (deploy/*.lock)
#   --stage app    install the project from DIR (pyproject.toml) without dependencies, then check it
#   --stage all    both (default)
#   --variant      cpu (default): the CPU builds of torch and torchvision; cuda: PyPI's CUDA builds
#                  plus deploy/requirements-cuda.lock (their CUDA libraries, pinned)
#   --torch-index  where torch and torchvision come from (always the same index: torchvision's C++
#                  operators are built for one torch build): auto (default) =
#                  https://download.pytorch.org/whl/cpu for cpu, PyPI for cuda; pip-config = whatever
#                  pip is configured with (tests use this); or any index URL
#   --src DIR      the folder holding pyproject.toml (default: the folder above this script)
#   --require-bundled-model   fail unless the installed package holds pvit6d/weights/default/
#
# Environment: PYTHON (default python3) creates the venv. Nothing here reads a secret.
set -eu

stage=all
variant=cpu
torch_index=auto
here=$(cd "$(dirname "$0")" && pwd)
src=$(dirname "$here")
require_model=0
venv=

die() {
    echo "install.sh: $*" >&2
    exit 2
}

while [ $# -gt 0 ]; do
    case "$1" in
        --stage) [ $# -ge 2 ] || die "--stage needs a value"; stage=$2; shift 2 ;;
        --variant) [ $# -ge 2 ] || die "--variant needs a value"; variant=$2; shift 2 ;;
        --torch-index) [ $# -ge 2 ] || die "--torch-index needs a value"; torch_index=$2; shift 2 ;;
        --src) [ $# -ge 2 ] || die "--src needs a value"; src=$2; shift 2 ;;
        --require-bundled-model) require_model=1; shift ;;
        -*) die "unknown option $1" ;;
        *) [ -z "$venv" ] || die "one VENV expected, got '$venv' and '$1'"; venv=$1; shift ;;
    esac
done

[ -n "$venv" ] || die "usage: install.sh [options] VENV"
case "$stage" in deps|app|all) ;; *) die "--stage must be deps, app or all, got '$stage'" ;; esac
case "$variant" in cpu|cuda) ;; *) die "--variant must be cpu or cuda, got '$variant'" ;; esac

lock="$here/requirements.lock"
cuda_lock="$here/requirements-cuda.lock"
[ -f "$lock" ] || die "the lock file is missing: $lock"

# The version pinned for a package in the lock file (exact '==' pins only).
pin() {
    line=$(grep -i -E "^$1==" "$lock" || true)
    [ -n "$line" ] || die "$lock pins no version of $1"
    echo "$line"
}

if [ "$stage" = deps ] || [ "$stage" = all ]; then
    if [ ! -x "$venv/bin/python" ]; then
        "${PYTHON:-python3}" -m venv "$venv"
    fi
    py="$venv/bin/python"
    # pip and setuptools first (the project is built with the pinned setuptools, without isolation).
    "$py" -m pip install --quiet "$(pin pip)" "$(pin setuptools)"
    # torch and torchvision together from torch's index (no dependencies from there: those come pinned
    # from the lock below; the lock's torch and torchvision pins are then already satisfied). Then the
    # lock with --no-deps: exactly the pinned set, nothing resolved beyond it (pip check, in the app
    # stage, fails if the set is not closed).
    torch_pair() { "$py" -m pip install --quiet --no-deps "$@" "$(pin torch)" "$(pin torchvision)"; }
    case "$torch_index" in
        auto)
            if [ "$variant" = cpu ]; then
                torch_pair --index-url https://download.pytorch.org/whl/cpu
            else
                torch_pair --index-url https://pypi.org/simple
            fi ;;
        pip-config) torch_pair ;;
        *) torch_pair --index-url "$torch_index" ;;
    esac
    if [ "$variant" = cuda ]; then
        [ -f "$cuda_lock" ] || die "the CUDA lock file is missing: $cuda_lock"
        "$py" -m pip install --quiet --no-deps --requirement "$lock" --requirement "$cuda_lock"
    else
        "$py" -m pip install --quiet --no-deps --requirement "$lock"
    fi
fi

if [ "$stage" = app ] || [ "$stage" = all ]; then
    py="$venv/bin/python"
    [ -x "$py" ] || die "no virtual environment at $venv (run --stage deps first)"
    [ -f "$src/pyproject.toml" ] || die "no pyproject.toml in $src"
    "$py" -m pip install --quiet --no-deps --no-build-isolation "$src"
    # Every dependency declared in pyproject.toml is satisfied by the pinned set.
    "$py" -m pip check
    # The installed package imports, and finds its gRPC contract (protos/ installed beside it); timm
    # imports, and with it torchvision, whose C++ operators fail to load beside another torch build
    # ('operator torchvision::nms does not exist'): the hybrid models' stem needs both.
    "$py" -c "import service.app, timm; from pvit6d.grpc_stubs import protos_dir; print('contract:', protos_dir())"
    if [ "$require_model" = 1 ]; then
        "$py" -c "
import sys
from pvit6d.inference import DEFAULT_CHECKPOINT as d
missing = [n for n in ('model.json', 'model.safetensors') if not (d / n).is_file()]
if missing:
    sys.exit(f'install.sh: the bundled default model is missing {missing} in {d}')
print('bundled model:', d)"
    fi
fi
