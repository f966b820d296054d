"""What a reader sees: documents built from DataFrames and plain metadata dicts.

This layer imports neither ``solvers`` nor ``bench``.
"""
