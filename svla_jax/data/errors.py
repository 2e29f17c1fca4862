"""Exception classes of the data pipeline.

Every error names the bad value (path, feature, dataset / episode / step) and, where there is one, the
fix. All derive from `DataError`, so a caller can catch the whole family; the ones that correspond to a
built-in category also derive from it (`FileNotFoundError`, `ValueError`).
"""


class DataError(Exception):
    """Base class of every error raised by `svla_jax.data`."""


class DatasetNotFoundError(DataError, FileNotFoundError):
    """A data directory, dataset or dataset version does not exist.

    The message lists the paths searched and the datasets that were found in the data directory.
    """


class FeatureSpecError(DataError, ValueError):
    """A dataset's features.json lacks a feature the pipeline reads, or declares it with the wrong spec.

    The message names the feature (e.g. 'steps/observation/state'), what was expected and what was found.
    """


class EpisodeFormatError(DataError, ValueError):
    """An episode's stored arrays disagree with each other (e.g. 30 actions but 29 images, or no steps)."""


class NonFiniteValueError(DataError, ValueError):
    """A stored action or state is NaN or infinite; the message names dataset, episode and step."""


class ShardReadError(DataError, OSError):
    """A TFRecord shard is missing, truncated or corrupt; the message names the file."""


class ImageDecodeError(DataError, ValueError):
    """Stored image bytes could not be decoded into an RGB image; the message names the sample."""


class StatisticsError(DataError, ValueError):
    """Normalisation statistics are missing for a dataset, or malformed."""


class TokenLengthError(DataError, ValueError):
    """A tokenised prompt or instruction is longer than the configured fixed length."""


class DataConfigError(DataError, ValueError):
    """A data config field has a bad value; the message names the field and the accepted values."""
