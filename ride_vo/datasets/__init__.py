"""Sequence readers: stereo folders, SCARED keyframe folders, monocular video/images."""

from ride_vo.datasets.base import Frame, Sequence, StereoCalibration

__all__ = ["Frame", "Sequence", "StereoCalibration"]
