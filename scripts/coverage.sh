#!/usr/bin/env bash
# Branch coverage of the four packages over the test suite, subprocesses included: the CLIs the tests run
# (builders, slotmim-train, slotmim-eval, torchrun's ranks), multiprocessing workers (the build's process
# pool, DataLoader workers, rollout workers) and processes that leave through os._exit are measured too.
#
#   bash scripts/coverage.sh                 # the suite without the slow tests (the default: -m "not slow")
#   bash scripts/coverage.sh tests/builders/test_shards.py -m "not slow" # any pytest arguments instead
#
# How: coverage's `patch = subprocess, fork, _exit` (coverage >= 7.10) starts measurement in every child
# Python; each process writes its own data file (parallel), combined at the end. Expensive on a small
# box (the suite runs about twice as slowly); not part of .ci/run. Writes .coverage-data/ and htmlcov/.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
DATA="$PWD/.coverage-data"
RC="$DATA/coveragerc"
rm -rf "$DATA" && mkdir -p "$DATA"
cat > "$RC" <<RC
[run]
branch = true
parallel = true
source = builders, slotmim, evals, slotmim_core, viewer
data_file = $DATA/cov
patch = subprocess, fork, _exit
sigterm = true
[report]
skip_empty = true
precision = 1
RC
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
[ $# -eq 0 ] && set -- -m "not slow"
status=0
"$PY" -m coverage run --rcfile="$RC" -m pytest -q -p no:cacheprovider "$@" || status=$?
"$PY" -m coverage combine --rcfile="$RC" -q "$DATA"
"$PY" -m coverage report --rcfile="$RC" --sort=cover | tail -n 40
"$PY" -m coverage html --rcfile="$RC" -q -d htmlcov
exit $status
