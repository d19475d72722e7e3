"""The 2.5D Active Appearance Model (paper sec. 3.1): Procrustes, PCA, reference frame, files."""
