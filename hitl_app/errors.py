"""The package's exception hierarchy: one base class, a few named failures.

Expected failures inside a running session (an identification that finds nothing, a design
that does not converge) come back as result objects with a status; these exceptions are for
programming errors and for input that cannot be used at all.
"""


class HitlError(Exception):
    """Base class of every error raised by hitl_app."""


class ShapeError(HitlError, ValueError):
    """An argument has the wrong shape, non-finite entries or the wrong definiteness."""


class NashError(HitlError, RuntimeError):
    """No stabilizing feedback Nash equilibrium was found; carries the residual reached."""

    def __init__(self, message: str, *, residual: float = float("nan"), iterations: int = 0):
        super().__init__(message)
        self.residual = residual
        self.iterations = iterations


class PlantError(HitlError, RuntimeError):
    """The plant was used against its contract (for example stepped before reset)."""


class ConfigError(HitlError, ValueError):
    """A configuration file or override is invalid; the message names the field."""


class LogFormatError(HitlError, ValueError):
    """A file is not a hitl_app session log (foreign, truncated beyond use, or newer layout)."""


class SessionLogError(HitlError, RuntimeError):
    """The session log writer was misused or its thread failed (the message says why)."""


class StudySummaryError(HitlError, ValueError):
    """A study folder holds nothing to summarise (the message says why)."""


class MalformedMessage(HitlError, ValueError):
    """A websocket message that does not follow the protocol (the message says how)."""


class ExportError(HitlError, ValueError):
    """An export that cannot be done as asked (the message says why, in one line)."""
