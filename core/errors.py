"""The project's exception tree.

Small and flat, like python-can's: every error subclasses a builtin so callers that only know
``ValueError`` or ``OSError`` still catch it, and every message names the thing at fault and the fix.
The CLI turns any ``QuakeloopError`` into a one-line message and exit code 2.
"""

from __future__ import annotations


class QuakeloopError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(QuakeloopError, ValueError):
    """A config file or key is missing, mistyped or out of range."""


class DataError(QuakeloopError, ValueError):
    """Input data (a record, a CSV, a measured channel) is malformed or in the wrong unit."""


class UsageError(QuakeloopError, ValueError):
    """A command-line argument is wrong (unknown name, negative PGA, ...)."""


class FISFileError(QuakeloopError, ValueError):
    """A FIS file (.json or MATLAB .fis) cannot be read; the message names the line or field."""


class FrameError(QuakeloopError, ValueError):
    """A CAN frame failed validation (id, DLC, checksum, counter, range)."""

    reason: str  # machine-readable, one of drivers.codec.REASONS (set by drivers.codec.rejected)


class BusError(QuakeloopError, OSError):
    """The CAN bus cannot be opened, went bus-off, or the interface is down."""


class PlatformError(QuakeloopError, OSError):
    """This machine refused a run-time set-up step it was asked for (e.g. the idle pollers of --idle-poll)."""


class DeployRejected(QuakeloopError, PermissionError):
    """A controller artifact was refused by validation, signature or access control."""
