"""matrack-rt: the MATrack nighttime UAV tracker as ONNX graphs and a torch-free runtime.

``import matrack_rt`` needs numpy, OpenCV and onnxruntime only; the torch reference model lives in
``matrack_rt.model`` (torch extra).
"""

__version__ = "0.1.0"

from .errors import (  # noqa: E402
    BoxTypeError, ConfigError, DatasetError, FrameTypeError, InvalidBoxError, InvalidFrameError,
    MATrackError, ModelFileError, ModelMismatchError, NotInitializedError, UnknownTargetError, WeightsError,
)

from .session import LostSearch, ModelMetadata, OnnxModel, default_providers  # noqa: E402
from .loader import default_model_path, load_model  # noqa: E402
from .tracker import Tracker, TrackResult  # noqa: E402
from .multi import MultiTracker  # noqa: E402

__all__ = [
    "__version__", "Tracker", "MultiTracker", "TrackResult", "OnnxModel", "ModelMetadata", "LostSearch", "default_providers",
    "default_model_path", "load_model", "MATrackError", "InvalidFrameError", "FrameTypeError", "InvalidBoxError",
    "BoxTypeError", "NotInitializedError", "ModelFileError", "ModelMismatchError", "ConfigError",
    "DatasetError", "WeightsError", "UnknownTargetError",
]
