"""The launcher's own user error (the others live where they are raised: ConfigError, CheckpointError,
RunDirError, DatasetError). ``coteach`` prints any of them as one line and exits with status 2."""
from __future__ import annotations


class UsageError(RuntimeError):
    """An input the command cannot use: a missing file, an unavailable device or package, a bad size."""
