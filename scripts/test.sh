#!/usr/bin/env bash
# The test command: set up (fresh machine OK), run the C++ tests, then pytest.
#   scripts/test.sh [pytest args...]
set -euo pipefail
cd "$(dirname "$0")/.."

scripts/setup.sh dev
scripts/test_native.sh

echo "test: pytest"
# The console script (not `python -m pytest`) keeps the source tree off
# sys.path, so the installed package with its native core is what is tested.
set +e
.venv/bin/pytest "$@"
status=$?
set -e
if [ "$status" -eq 5 ]; then
  echo "test: pytest collected no tests; that is a failure" >&2
  exit 1
fi
exit "$status"
