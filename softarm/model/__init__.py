"""The arm's model: parameters (`Arm`), PCC kinematics, Euler-Lagrange dynamics with Bouc-Wen
hysteresis, payloads, reference trajectories, and their N-section versions.

This package imports nothing: each module is imported by its own path, so that importing one
loads no other.
"""
