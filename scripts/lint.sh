#!/usr/bin/env bash
# Style checks; exits non-zero on any finding. Nothing is rewritten.
#   scripts/lint.sh
# To fix: .venv/bin/ruff check --fix . && .venv/bin/ruff format .   (Python, by pyproject.toml)
#         .venv/bin/clang-format -i <the files it names>             (C++, by .clang-format)
set -euo pipefail
cd "$(dirname "$0")/.."

for tool in ruff clang-format; do
  if [ ! -x ".venv/bin/$tool" ]; then
    echo "lint: .venv/bin/$tool not found (scripts/setup.sh dev installs it)" >&2
    exit 2
  fi
done

# Python: lint rules and formatting, both from [tool.ruff] in pyproject.toml.
.venv/bin/ruff check .
.venv/bin/ruff format --check .
echo "lint: ruff ok"

# C++ (native/), by .clang-format. The generated elimination template is left as its
# generator (scripts/generate_p35p_template.py, sympy) writes it: tests/test_p35p_generator.py
# checks that it is byte for byte the generator's output, and formatting would touch
# nearly every one of its lines.
git ls-files --cached --others --exclude-standard 'native/*.h' 'native/*.cc' \
    ':!native/src/solvers/p35p_template.generated.h' |
  xargs .venv/bin/clang-format --dry-run --Werror
echo "lint: clang-format ok"
