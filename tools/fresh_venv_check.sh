#!/usr/bin/env bash
# A new user's first steps on a fresh machine: clone this repository's committed branch, install it
# into a new virtual environment with the README's command, and run the given test files (default:
# the three that check installation-sensitive behaviour; no arguments beyond them, so the suite's
# own options from pyproject.toml apply). Prints the CPU it ran on.
#
#   tools/fresh_venv_check.sh [BRANCH] [TEST_FILE ...]
set -euo pipefail
repo=$(git -C "$(dirname "$0")" rev-parse --show-toplevel)
branch=${1:-$(git -C "$repo" rev-parse --abbrev-ref HEAD)}
shift || true
tests=("$@")
if [ ${#tests[@]} -eq 0 ]; then
  tests=(tests/test_flow.py tests/test_first_contact.py tests/test_piv_io.py)
fi
work=$(mktemp -d /tmp/jaxfil-fresh.XXXXXX)
trap 'rm -rf "$work"' EXIT
git clone --quiet --branch "$branch" "$repo" "$work/clone"
python3 -m venv "$work/venv"
# shellcheck disable=SC1091
source "$work/venv/bin/activate"
cd "$work/clone"
unset PYTHONPATH  # the clone's code only, never a development checkout's
export OPENBLAS_NUM_THREADS=1
pip install --quiet -e '.[test]'
lscpu | grep -E '^(Model name|CPU\(s\)|Vendor ID)' || true
python -c "import jax, jaxfil, piv, inverse; print('jax', jax.__version__, 'from', jaxfil.__file__)"
python -m pytest -q "${tests[@]}"
