"""Initial poses: :mod:`~splatreg.init.global_sweep` (``init="global"``: super-Fibonacci sweep
of vmapped trimmed ICP), :mod:`~splatreg.init.features` (``"fast"`` / ``"features"`` /
``"robust"`` / ``"learned"``) built from :mod:`~splatreg.init.keypoints` (voxel keypoints,
normals, FPFH), :mod:`~splatreg.init.ransac` (vmapped 3-point RANSAC),
:mod:`~splatreg.init.stages` (seeds, basin sweep, the ambiguity decision) and
:mod:`~splatreg.init.overlap_icp` (overlap-aware keypoint ICP)."""
