"""Benchmark data: ``pairs3d`` (mesh views), ``images2d`` (photos, stereo), ``permutation``."""
