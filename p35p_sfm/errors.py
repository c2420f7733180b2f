"""Errors meant for the user: raised by the steps, reported by the command line without a traceback."""

from __future__ import annotations


class PipelineError(Exception):
    """A problem the user can fix (bad input, missing data, wrong setting)."""


class ConfigError(PipelineError):
    """An invalid configuration: unknown section or key, or a value of the wrong type."""
