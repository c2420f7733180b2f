#!/usr/bin/env bash
# Style checks; exits non-zero on any finding. Nothing is rewritten.
#   scripts/lint.sh
# To fix the C++ formatting: .venv/bin/clang-format -i <the files it names>
set -euo pipefail
cd "$(dirname "$0")/.."

clang_format="${CLANG_FORMAT:-.venv/bin/clang-format}"
if [ ! -x "$clang_format" ] && ! command -v "$clang_format" >/dev/null; then
  echo "lint: $clang_format not found (scripts/setup.sh dev installs it)" >&2
  exit 2
fi

# C++ (native/), by .clang-format. The generated elimination template is left as its
# generator (scripts/generate_p35p_template.py, sympy) writes it: tests/test_p35p_generator.py
# checks that it is byte for byte the generator's output, and formatting would touch
# nearly every one of its lines.
git ls-files --cached --others --exclude-standard 'native/*.h' 'native/*.cc' \
    ':!native/src/solvers/p35p_template.generated.h' |
  xargs "$clang_format" --dry-run --Werror
echo "lint: clang-format ok"
