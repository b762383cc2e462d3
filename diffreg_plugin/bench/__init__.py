"""Offline benchmarks: reference hosts, data, classical baselines and the runners.

``hosts/`` (Lepard-, ELoFTR- and 2D3D-MATR-style models trained from scratch), ``data/``
(pairs from real meshes and photos, the permutation problem), ``baselines/`` (FPFH + RANSAC +
ICP, CPD, SIFT + RANSAC), ``runners/`` (one benchmark per module, ``train_demo_weights``);
``reporting`` and ``training`` are shared by the runners.
"""
