"""Evaluation: the paper's experiments (rotation MMA, relative pose AUC, tissue tracking)
and trajectory accuracy. Pure metrics live in :mod:`ride_vo.eval.metrics`; every module
here imports without torch."""
