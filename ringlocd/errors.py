"""The one exception tree of ringlocd.

Everything the package raises on purpose derives from :class:`RinglocError`, so callers (the CLI,
the daemon) can catch the whole family without a bare ``except``. Each message names *what* went
wrong and *where* (a file, a URL parameter, a config key).
"""

from __future__ import annotations


class RinglocError(Exception):
    """Base of every error ringlocd raises on purpose."""


class ConfigError(RinglocError, ValueError):
    """A configuration value, CLI option or source-URL parameter is unknown or malformed."""


class CameraError(RinglocError):
    """Base of the errors a camera driver raises."""


class CameraUnavailable(CameraError):
    """The camera cannot be opened or has gone away (unplugged, busy, driver not available)."""


class CaptureTimeout(CameraError):
    """A capture did not complete before its wall-clock deadline."""


class BadFrame(CameraError):
    """A driver produced a frame that breaks the contract (size, dtype, empty, non-monotonic)."""


class EndOfStream(CameraError):
    """A finite source (a recorded take) has no more frames."""


class BadRecording(RinglocError):
    """A recorded take is malformed. The message names the file and the problem."""

    def __init__(self, path: object, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


class ModelError(RinglocError):
    """A detector model file is missing, corrupt, or not laid out as the runtime expects."""

    def __init__(self, path: object, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem
