"""The reference hosts the product ships and the loaders of pretrained weights.

:mod:`.lepard` (Lepard-style point-cloud matcher), :mod:`.eloftr` (Efficient-LoFTR-style image
matcher), :mod:`.matr2d3d` (2D3D-MATR-style image-to-point-cloud matcher), all trainable from
random init; :mod:`.lightglue` (pretrained DISK / ALIKED / XFeat + LightGlue read from the scm
wheels' files into kornia's classes); :mod:`.zoo` (the shipped weights by name).
"""
