#!/usr/bin/env bash
# Build and run the C++ tests of the native core (no Python needed but for Eigen's location).
#   scripts/test_native.sh             Release build
#   scripts/test_native.sh --sanitize  AddressSanitizer + UndefinedBehaviorSanitizer
set -euo pipefail
cd "$(dirname "$0")/.."

build="build/native-tests"
cmake_args=(-DCMAKE_BUILD_TYPE=Release)
if [ "${1:-}" = "--sanitize" ]; then
  build="build/native-tests-sanitize"
  cmake_args=(-DCMAKE_BUILD_TYPE=RelWithDebInfo -DP35P_SANITIZE=ON)
fi
python="${PYTHON:-$PWD/.venv/bin/python}"
echo "test_native: $build"
cmake -S native -B "$build" "${cmake_args[@]}" -DPython_EXECUTABLE="$python" >/dev/null
cmake --build "$build" -j2 >/dev/null
ASAN_OPTIONS=detect_leaks=1:abort_on_error=1 UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1 \
  ctest --test-dir "$build" --output-on-failure
