"""User-facing errors.

Every mistake a user can make (bad config, unknown name, foreign file) raises
:class:`NeuroflockError`; the CLI prints its message on one line and exits with
status 2. Programming errors stay ordinary exceptions with tracebacks.
"""


class NeuroflockError(Exception):
    """An error caused by user input; its message is meant to be shown as is."""


class ConfigError(NeuroflockError):
    """A configuration value is missing, unknown or out of range."""


class FileFormatError(NeuroflockError):
    """A file on disk is corrupt, foreign, or was written with an incompatible config."""
