"""The short version of the native fuzz driver: no crash, hang, NaN or invalid output."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "fuzz_native.py"


def test_fuzz_native_quick() -> None:
    result = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--quiet", "--seed", "0"],
        capture_output=True,
        text=True,
        timeout=900,  # the driver reports hangs itself after 60 s
    )
    # On failure the driver's table, failure examples and replay commands are the message.
    assert result.returncode == 0, result.stdout[-6000:] + result.stderr[-3000:]
    summary = json.loads(next(line[5:] for line in result.stdout.splitlines() if line.startswith("JSON ")))
    assert summary["totals"]["solver"]["inputs"] >= 30000
    assert summary["totals"]["estimator"]["inputs"] >= 100
