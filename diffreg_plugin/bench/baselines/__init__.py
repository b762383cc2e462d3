"""Classical baselines: FPFH + RANSAC + ICP and CPD (``classical3d``), SIFT (``classical2d``)."""
