#!/usr/bin/env bash
# CUDA parity and speed of the kernels in one call, for a session lent a GPU (issue 2).
#
# Runs every device-parametrised kernel and pipeline test on CUDA (they skip on a CPU-only
# machine), then scripts/bench_kernels.py on CUDA (wall-clock time) and the same sizes on the
# machine's CPU cores for comparison, writing each log under $OUT (default: device_out/).
#
# The GPU machines of this workplace have PyTorch, numpy, scipy, OpenCV, PyYAML, click, pytest and
# hypothesis but not kornia, and nothing can be fetched there. Carry kornia as wheels:
#
#     echo /.whl/ >> .git/info/exclude
#     .venv/bin/python -m pip download --no-deps --only-binary=:all: --python-version 3.12 \
#         -d .whl "kornia==$(.venv/bin/python -c 'import kornia; print(kornia.__version__)')" kornia_rs
#
# (kornia_rs: add the --platform manylinux_2_17_x86_64 ... flags of the device README), then call
# the device tool with carry [".whl"] and the command `bash scripts/device_check.sh`.
# The project is not installed there: a shim on PYTHONPATH maps the folders into `handtraj`.
#
# Locally, a CPU dry run of the same steps: PYTHON=.venv/bin/python DEVICE=cpu SIZES=1000 bash scripts/device_check.sh

set -uo pipefail
cd "$(dirname "$0")/.."
REPO=$PWD
PYTHON=${PYTHON:-python3}
DEVICE=${DEVICE:-cuda}
SIZES=${SIZES:-"1000 10000 100000 1000000"}
OUT=${OUT:-$REPO/device_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1

if ! "$PYTHON" -c "import kornia" 2>/dev/null; then
    ls .whl/*.whl >/dev/null 2>&1 || { echo "kornia is missing and no .whl/ wheels were carried (see the header)"; exit 2; }
    "$PYTHON" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || exit 2
    export PYTHONPATH=/tmp/site${PYTHONPATH:+:$PYTHONPATH}
fi
if ! "$PYTHON" -c "import handtraj.kernels" 2>/dev/null; then
    shim=$(mktemp -d)/shim
    mkdir -p "$shim/handtraj"
    for top in kernels tensorpipe configs; do ln -s "$REPO/$top" "$shim/handtraj/$top"; done
    export PYTHONPATH=$shim${PYTHONPATH:+:$PYTHONPATH}
fi

{
    "$PYTHON" -c "import torch, kornia; print('torch', torch.__version__, 'kornia', kornia.__version__, 'cuda', torch.cuda.is_available(), torch.cuda.get_device_name(0) if torch.cuda.is_available() else '')"
    command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
} 2>&1 | tee "$OUT/device.txt"

# device-parametrised tests only (their ids carry the device name); a failure is reported, the benchmark still runs
"$PYTHON" -m pytest -q -p no:cacheprovider tests -k "$DEVICE" 2>&1 | tee "$OUT/tests_$DEVICE.txt"
tests_rc=${PIPESTATUS[0]}

# shellcheck disable=SC2086
"$PYTHON" scripts/bench_kernels.py --device "$DEVICE" --clock wall --chunk 262144 --sizes $SIZES 2>&1 | tee "$OUT/bench_$DEVICE.txt"
bench_rc=${PIPESTATUS[0]}
if [ "$DEVICE" != cpu ]; then  # the same sizes on every CPU core of that machine, wall clock, for the ratio
    # shellcheck disable=SC2086
    "$PYTHON" scripts/bench_kernels.py --device cpu --clock wall --threads 0 --sizes $SIZES 2>&1 | tee "$OUT/bench_cpu.txt"
fi
echo "tests exit $tests_rc, benchmark exit $bench_rc"
exit $(( tests_rc != 0 && tests_rc != 5 || bench_rc != 0 ))
