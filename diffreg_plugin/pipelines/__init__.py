"""What ``diffreg register`` and ``diffreg match`` run, as library functions.

:mod:`.registration` (host + head, read-out, RANSAC pose or flow), :mod:`.fpfh` (the classical
FPFH + RANSAC fallback), :mod:`.matching` (image pairs through the reference host or LightGlue).
"""
