"""One error base for everything matrack-rt rejects, so callers can catch it in one place.

Each subclass also derives from the builtin users expect (ValueError, TypeError, OSError), so
``except ValueError`` keeps working.
"""


class MATrackError(Exception):
    """Base of every error raised by matrack-rt on bad input, files or configuration."""


class InvalidFrameError(MATrackError, ValueError):
    """A frame with the wrong shape, channel count or size."""


class FrameTypeError(MATrackError, TypeError):
    """A frame that is not a numpy array of uint8."""


class InvalidBoxError(MATrackError, ValueError):
    """A box that is not 4 finite numbers with positive size overlapping the frame."""


class BoxTypeError(MATrackError, TypeError):
    """A box of the wrong type (not a sequence or array of 4 numbers)."""


class NotInitializedError(MATrackError, RuntimeError):
    """track()/update() called before init()."""


class ModelFileError(MATrackError, OSError):
    """A model file that is missing, unreadable, not ONNX, or not a matrack-rt graph."""


class ModelMismatchError(MATrackError, ValueError):
    """Two graphs that do not belong together, or graphs whose inputs contradict their metadata."""


class ConfigError(MATrackError, ValueError):
    """An invalid configuration value."""


class DatasetError(MATrackError, ValueError):
    """A dataset folder that does not match the expected layout."""


class WeightsError(MATrackError, OSError):
    """A pretrained weights file that is missing, unreadable or not the expected one (sha256)."""


class UnknownTargetError(MATrackError, KeyError):
    """A target id that a MultiTracker does not track (never added, or removed)."""
