"""One exception hierarchy with readable messages (evo style)."""


class EpidiffError(Exception):
    """Base class of every error raised on purpose by the suite."""


class DatasetError(EpidiffError, ValueError):
    """A dataset file or folder is missing or malformed; the message names the path."""


class ConfigError(EpidiffError, ValueError):
    """A parameter has a bad name or value; the message names the parameter."""


class CheckpointError(EpidiffError, ValueError):
    """A checkpoint is missing, malformed or from an incompatible configuration."""
