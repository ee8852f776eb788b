"""One exception class per failure kind.

Library code raises these; what to do about them (stop, warn, count and go on) is the caller's
choice. Every message names the file and, where it applies, the byte offset, so a command-line
program can print ``str(exc)`` as its one line of error.
"""


class RazorError(Exception):
    """Base class of every error the toolkit raises on purpose."""


class TlogError(RazorError):
    """A file cannot be read as a MAVLink telemetry log (empty, not a tlog, unreadable)."""


class TlogWarning(UserWarning):
    """Part of a tlog was skipped (corrupt records, truncated tail); the readable part was kept."""


class ParamError(RazorError):
    """A parameter name is unknown or its value is outside the allowed set."""


class ManifestError(RazorError):
    """A manifest is missing, malformed, or lacks a required key."""


class RecordingError(RazorError):
    """A recording is inconsistent (shapes, units) or lacks what an operation needs."""
