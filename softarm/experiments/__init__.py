"""What is run on the twin or the rig: the paper's study, robustness, sweeps, calibration,
identification, kinematic validation, excitation programmes, tracking metrics and the
paper's Table II.

This package imports nothing: each module is imported by its own path, so that importing one
loads no other.
"""
