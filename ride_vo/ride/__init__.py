"""The RIDE network and its training (needs the ``train`` extra: torch and e2cnn).

Nothing in the runtime path imports this subpackage; inference uses the ONNX export
through ``ride_vo.features``.
"""
