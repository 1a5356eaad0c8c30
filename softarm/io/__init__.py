"""Files in and out: experiment logs, output folders, the study's figures and HTML report,
animations.

This package imports nothing: each module is imported by its own path, so that importing one
loads no other.
"""
