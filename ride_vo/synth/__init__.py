"""Synthetic endoscopic stereo sequences with exact depth, poses and correspondences.

``SynthConfig`` says what to render, ``Scene`` builds the tissue, rig and camera path and
renders frames, ``render_sequence`` yields them, and :mod:`ride_vo.synth.write` writes them
as a stereo folder or a SCARED keyframe. Units: mm, camera-to-world poses whose world is
the first left camera. numpy/OpenCV only (no torch).
"""

from ride_vo.synth.camera import MOTIONS, make_calibration
from ride_vo.synth.render import DEFORMS, Scene, SynthConfig, SynthFrame, render_sequence

__all__ = [
    "DEFORMS",
    "MOTIONS",
    "Scene",
    "SynthConfig",
    "SynthFrame",
    "make_calibration",
    "render_sequence",
]
