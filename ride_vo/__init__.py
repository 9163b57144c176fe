"""ride-vo: visual odometry for endoscopic stereo video on RIDE keypoints.

The runtime path (reading sequences, feature extraction with onnxruntime, tracking,
evaluation) imports without torch; training and export need the ``train`` extra.
"""

__version__ = "0.1.0"

from ride_vo.errors import RideVOError  # noqa: E402

__all__ = ["RideVOError", "__version__"]
