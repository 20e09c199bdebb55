#!/usr/bin/env bash
# Installs acqlib and everything it needs into the current Python environment.
#   bash scripts/setup.sh          runtime only
#   bash scripts/setup.sh test     runtime and test dependencies
#   bash scripts/setup.sh notebook runtime and JupyterLab, to open notebooks/explore.ipynb
# scikit-learn-extra 0.3.0's wheels are built against NumPy 1 and fail to import under NumPy 2, so it is
# built from its source distribution against the installed NumPy (no build isolation); that takes about a minute.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
extras=""
[ "${1:-}" = "test" ] && extras="[test]"
[ "${1:-}" = "notebook" ] && extras="[notebook]"
# Exact versions from requirements.lock (a reproducible environment; the lower bounds in pyproject.toml are for users
# who bring their own): ACQLIB_UNLOCKED=1 installs the newest versions those bounds allow instead.
lock=()
[ -z "${ACQLIB_UNLOCKED:-}" ] && [ -f requirements.lock ] && lock=(-c requirements.lock)
# The tools that build scikit-learn-extra from source (below, without build isolation) at exact versions, so the build
# is the same next year: a new Cython or setuptools release cannot break or change it.
BUILD_TOOLS=("setuptools==84.2.1" "wheel==0.48.0" "cython==3.3.2")
"$PY" -m pip install --upgrade "pip>=23" "${BUILD_TOOLS[@]}"
"$PY" -m pip install "${lock[@]}" "numpy>=2.0" "scipy>=1.11" "scikit-learn>=1.3"
if ! "$PY" -c "import sklearn_extra.cluster" >/dev/null 2>&1; then
    "$PY" -m pip install "${lock[@]}" --no-build-isolation --no-binary scikit-learn-extra "scikit-learn-extra>=0.3.0"
fi
"$PY" -m pip install "${lock[@]}" -e ".${extras}"
