"""Pose evaluation: ADD, ADD-S, ADD(S), PoseCNN's AUC, share under 2 cm, BOP's 0.1 x diameter recall."""

from synth.eval.evaluate import Estimates, GroundTruth, evaluate, load_estimates, load_ground_truth

__all__ = ["Estimates", "GroundTruth", "evaluate", "load_estimates", "load_ground_truth"]
