"""Evaluation: the paper's depth metrics and a classical plane-sweep stereo baseline."""
