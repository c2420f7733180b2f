#!/usr/bin/env bash
# The main job on a built-in synthetic scene: render images with a different
# focal length each, reconstruct them, evaluate against the known truth.
#   scripts/demo.sh [OUT_DIR] [p35p-sfm demo options...]
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
out="${1:-demo-output}"
[ $# -gt 0 ] && shift
exec .venv/bin/p35p-sfm demo "$out" "$@"
