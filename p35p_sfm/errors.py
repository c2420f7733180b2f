"""Errors meant for the user, and the command-line wrapper that reports them."""

from __future__ import annotations

import logging
import sys
from typing import Callable

import pycolmap


class PipelineError(Exception):
    """A problem the user can fix (bad input, missing data, wrong setting)."""


class ConfigError(PipelineError):
    """An invalid configuration: unknown section or key, or a value of the wrong type."""


def run_cli(body: Callable[[], None]) -> int:
    """Run a command's ``body`` and return its exit code: 0, or 1 after printing a PipelineError.

    Logging goes to stderr at INFO level; COLMAP's own log is limited to errors, since our
    warnings already name each skipped file and its INFO stream would bury them.
    """
    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s")
    pycolmap.logging.minloglevel = 2
    try:
        body()
    except PipelineError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0
