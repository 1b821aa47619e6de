"""The project's exception types.

Each subclasses the matching builtin so callers can catch either; every message names
the thing that was wrong, what was expected and what was found.
"""


class MainEnvError(Exception):
    """Base class: the CLI prints these as one line (``--debug`` for a traceback)."""


class ConfigError(MainEnvError, ValueError):
    """A configuration key or value is unknown or impossible."""


class DatasetError(MainEnvError, RuntimeError):
    """A dataset on disk is missing, incomplete, corrupt or of an unsupported schema."""


class CheckpointError(MainEnvError, RuntimeError):
    """A model checkpoint does not fit what was asked for."""


class ActionError(MainEnvError, ValueError):
    """An environment action has the wrong agent, shape, dtype or range."""
