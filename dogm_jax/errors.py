"""The project's own errors: bad input at a boundary, with a message that names the problem and
the fix. Scripts report a `DogmError` in one line (no traceback); everything else is a bug and
keeps its traceback. Each is also a `ValueError`, so callers that catch that keep working."""


class DogmError(ValueError):
    """Base class: a config, dataset or data source that cannot be used as given."""


class ConfigError(DogmError):
    """A config file, a config value or a ``--set`` override is invalid."""


class TrainingStopped(DogmError):
    """Training was stopped by a signal (SIGINT / SIGTERM) with its checkpoint kept: not a model
    to evaluate. Rerunning the same command resumes it."""
