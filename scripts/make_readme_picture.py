#!/usr/bin/env python
"""Regenerate the README picture: run the demo and keep its evaluation PNG.

    .venv/bin/python scripts/make_readme_picture.py [--work build/readme-demo]

Writes docs/images/demo-evaluation.png (camera centres from above against the
synthetic ground truth, and the focal error of each image).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from p35p_sfm.cli import main as cli_main

ROOT = Path(__file__).resolve().parents[1]
PICTURE = ROOT / "docs" / "images" / "demo-evaluation.png"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=ROOT / "build" / "readme-demo")
    args = parser.parse_args(argv)
    shutil.rmtree(args.work, ignore_errors=True)
    status = cli_main(["demo", str(args.work)])
    if status != 0:
        return status
    PICTURE.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(args.work / "evaluation.png", PICTURE)
    print(f"wrote {PICTURE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
