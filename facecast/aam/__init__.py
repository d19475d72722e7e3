"""The 2.5D Active Appearance Model (paper sec. 3.1): Procrustes, PCA, reference frame, files.

Modules: ``procrustes`` (3D generalised Procrustes), ``pca``, ``reference`` (reference frame, warp
tables, warps, photometric normalisation), ``model`` (``AAM``: build, synthesis, pose, drawing;
the pose convention is in its docstring), ``io`` (model files and the generic checked ``.npz``
format), ``data`` (training samples from annotated images or studio datasets), ``template`` (a
generic 3D face used as a depth prior), ``synthetic`` (small drawn training sets for tests and
benchmarks), ``commands`` (``facecast model ...``). Nothing is imported here so that importing one
module stays cheap.
"""
