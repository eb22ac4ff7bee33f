"""Procedural splats with known ground truth, for demos, tests and benchmarks.

A *shape* is a continuous surface: the union of a few solid primitives (ellipsoids, boxes,
capsules, capped cylinders) plus a colour field defined on space. :meth:`Shape.sample` draws
area-uniform points on the union's outer surface (points of one primitive that lie inside
another are rejected), with outward normals and colours, so two calls with different seeds are
two *independent* surface samplings of the same object, not jittered copies. :meth:`Shape.sdf`
is zero on that surface (exact distance outside for spheres, boxes, capsules and cylinders, a
first-order bound for ellipsoids), which lets tests check that points lie on the surface.

Splats built from a sample (:func:`splat_from_surface`) follow the conventions of a trained
3DGS PLY as loaded by :func:`splatreg.io.load_ply`, except that scales are linear:

* ``means`` on the surface; ``quats`` (wxyz) rotate the local z axis onto the outward normal,
  with a random spin about it, so each Gaussian is a flat disc;
* ``scales`` linear (``log_scales=False``): the two tangent axes about half the local spacing
  ``sqrt(area / n)`` (log-normal jitter), the normal axis a tenth of the smaller one;
* ``opacities`` are **logits** (pre-sigmoid), ``sigmoid`` of them lies in ``(0.5, 0.98)``;
* ``colors`` RGB ``(N, 3)`` in ``[0, 1]``, or SH ``(N, (d+1)^2, 3)`` when ``sh_degree=d`` is
  given (DC ``(rgb - 0.5) / C0``, higher bands zero, so colours are view-independent).

Registration pairs (:func:`make_pair`) come with ``T_gt``, the 4x4 transform taking SOURCE points
into the TARGET frame -- exactly what ``register(target, source).T`` should return.

Everything is host-side numpy (these are data generators, not kernels), deterministic given the
seed (an int, a ``numpy.random.Generator`` or a JAX PRNG key), and returns ``Gaussians`` of
``jax.numpy`` arrays in the requested dtype (float32 default; float64 needs ``jax_enable_x64``).
"""

from splatreg.synthetic.pairs import (
    add_noise, add_outliers, crop, make_pair, make_transform_gt, perturb_pose, pose_error,
    split_pair, transform_gaussians,
)
from splatreg.synthetic.primitives import (
    Box, Capsule, Cylinder, Ellipsoid, random_rotation, rotation_matrix,
)
from splatreg.synthetic.shapes import (
    SH_C0, SHAPE_NAMES, Shape, SurfaceSample, asymmetric_object, get_shape, room_scene,
    sample_surface, splat_from_surface, symmetric_object,
)

__all__ = [
    "Shape", "SurfaceSample", "SHAPE_NAMES", "SH_C0", "get_shape", "sample_surface",
    "splat_from_surface", "asymmetric_object", "symmetric_object", "room_scene",
    "Ellipsoid", "Box", "Capsule", "Cylinder", "random_rotation", "rotation_matrix",
    "make_transform_gt", "transform_gaussians", "add_noise", "add_outliers", "crop", "make_pair", "split_pair",
    "pose_error", "perturb_pose",
]
