"""The exception tree of backchannel.

Every error a user can trigger is a :class:`BackchannelError`; the CLI catches that one class,
prints ``error: <message>`` and exits with status 2. Anything else is a bug and keeps its
traceback.

::

    BackchannelError
    ├── ParameterError    a bad argument or configuration value
    ├── DataError         audio or annotation that cannot be used (names the file and place)
    └── CheckpointError   a saved artefact that is corrupt, foreign or from another version

Messages name the file and the place, what was expected and what was found, for example
``speech.wav: channel 3 does not exist; the file has 2 channels (0..1)``.
"""

from __future__ import annotations

__all__ = ["BackchannelError", "CheckpointError", "DataError", "ParameterError", "field_error_if"]


class BackchannelError(Exception):
    """Root of every error that bad input or configuration can cause."""


class ParameterError(BackchannelError, ValueError):
    """An argument or configuration field has an impossible value."""


class DataError(BackchannelError):
    """Audio or annotations that cannot be used as they are.

    The message starts with the file (and line or time, where there is one).
    """


class CheckpointError(BackchannelError):
    """A stored artefact (dataset, checkpoint, report) is corrupt or from another version."""


def field_error_if(condition: bool, config: object, field: str, must: str) -> None:
    """Raise ``ParameterError("Config.field=<value> <must>")`` where ``condition`` holds (a config's check)."""
    if condition:
        raise ParameterError(f"{type(config).__name__}.{field}={getattr(config, field)!r} {must}")
