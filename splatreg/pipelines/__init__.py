"""Pipelines: what a user calls. :mod:`~splatreg.pipelines.register` (``register``, ``merge``,
``Tracker``, ``track``), :mod:`~splatreg.pipelines.steps` (the steps they share: initial pose,
packaging), :mod:`~splatreg.pipelines.batch`, :mod:`~splatreg.pipelines.bundle`,
:mod:`~splatreg.pipelines.object_pose`, :mod:`~splatreg.pipelines.camera_loc`,
:mod:`~splatreg.pipelines.fuse`, :mod:`~splatreg.pipelines.preview` and
:mod:`~splatreg.pipelines.diffreg`."""
