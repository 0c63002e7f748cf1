"""The exceptions velm raises. Every message says what went wrong and what to do about it."""

from __future__ import annotations


class VelmError(Exception):
    """Base class of every error velm raises on purpose."""


class SpecError(VelmError):
    """A safety formula could not be parsed or does not fit the state variables."""

    def __init__(self, message: str, text: str | None = None, position: int | None = None):
        self.text = text
        self.position = position
        if text is not None and position is not None:
            pointer = " " * position + "^"
            message = f"{message}\n  {text}\n  {pointer}"
        super().__init__(message)


class CardError(VelmError):
    """A benchmark card is malformed: the message names the offending field."""

    def __init__(self, message: str, field: str | None = None, source: str | None = None):
        self.field = field
        self.source = source
        prefix = ""
        if source:
            prefix += f"{source}: "
        if field:
            prefix += f"field '{field}': "
        super().__init__(prefix + message)


class ExpressionError(VelmError):
    """An expression (dynamics, reward, learned formula) is not in the supported grammar or is not finite."""


class UnknownBenchmarkError(VelmError):
    """No built-in benchmark has this name."""


class ModelError(VelmError):
    """Model learning failed or was given unusable data."""


class ReachError(VelmError):
    """Reachability analysis was called with inconsistent arguments (statuses such as divergence are not errors)."""


class VerificationFailed(VelmError):
    """A controller could not be verified safe within the configured budget."""


class ConfigError(VelmError):
    """A configuration key or value is invalid."""


class RunDirectoryError(ConfigError):
    """A run or experiment directory cannot be used: a file a resume reads back is missing, truncated or corrupt,
    or the directory cannot be written (read-only, full, not a directory). The message names the file."""
