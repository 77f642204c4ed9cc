#!/usr/bin/env bash
# The large fuzz campaign over every reader (tests/test_fuzz_readers.py): N generated inputs per
# reader (default 100000), each read or refused with the reader's documented error and nothing
# else. Prints pytest's summary and hypothesis' statistics (how many inputs each reader ran).
#   bash scripts/fuzz_readers.sh [N] [pytest -k expression]
set -euo pipefail
cd "$(dirname "$0")/.."
export HANDTRAJ_FUZZ_EXAMPLES="${1:-100000}"
export HANDTRAJ_FUZZ_RANDOM=1   # new inputs each campaign (the suite itself draws a fixed set)
exec .venv/bin/python -m pytest -q -p no:cacheprovider tests/test_fuzz_readers.py --hypothesis-show-statistics \
    ${2:+-k "$2"}
