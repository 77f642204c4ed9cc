#!/usr/bin/env bash
# Set up ./.venv with handtraj and the extras named in $1 (comma-separated, default "all").
# With CI=true, HANDTRAJ_BROWSER=1 or --browser as $2: also Chromium (Debian package, apt-get) for
# the report's headless-browser test; where apt-get is missing or fails this only warns (the test skips).
#
# The `detect` extra (MediaPipe) is installed from a metadata-only repack of PyPI's mediapipe
# 0.10.14 wheel (scripts/repack_mediapipe.sh): the stock wheel requires opencv-contrib-python,
# which writes the same cv2/ folder as our opencv-python-headless, so uninstalling either breaks
# cv2. The repack points that requirement at opencv-python-headless and drops jax/jaxlib (used
# only by mediapipe's genai converter); the package files are byte-identical. `pip check` is clean.
set -euo pipefail
cd "$(dirname "$0")/.."
extras=${1:-all}
wheels=build/wheels

[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip wheel
case ",$extras," in
  *,all,*|*,detect,*)
    if ! ls "$wheels"/mediapipe-0.10.14+handtraj1-*.whl >/dev/null 2>&1; then
      PYTHON=.venv/bin/python bash scripts/repack_mediapipe.sh "$wheels"
    fi ;;
esac
.venv/bin/python -m pip install --find-links "$wheels" -e ".[$extras]"
.venv/bin/python -m pip check

if [ "${CI:-}" = "true" ] || [ "${HANDTRAJ_BROWSER:-}" = "1" ] || [ "${2:-}" = "--browser" ]; then
  if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then
    :
  elif command -v apt-get >/dev/null 2>&1; then
    sudo=""
    if [ "$(id -u)" -ne 0 ]; then sudo="sudo -n"; fi
    if ! { $sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends chromium; } >/dev/null 2>&1; then
      echo "install.sh: apt-get could not install chromium; the report's browser test will skip" >&2
    fi
  else
    echo "install.sh: no apt-get here; install Chromium yourself for the report's browser test" >&2
  fi
fi
