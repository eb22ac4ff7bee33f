"""JAX-native API: pure kernels a user can call inside their own ``jit``, ``vmap`` or ``grad``.

Everything here is a re-export of a kernel-layer function (no validation beyond shapes, no
torch conversion, no Python-side state).
"""

from splatreg.render.api import render, render_gaussians  # noqa: F401
from splatreg.render.projection import project_gaussians, splat_colors  # noqa: F401
from splatreg.init.global_sweep import kabsch_umeyama, super_fibonacci_quaternions  # noqa: F401
from splatreg.geometry.sh import eval_sh, rotate_sh, sh_basis, sh_rotation_matrix  # noqa: F401
from splatreg.geometry.transform import transform_arrays  # noqa: F401
from splatreg.geometry.gaussian_sdf import sdf_field, sdf_field_trunc  # noqa: F401
from splatreg.geometry.normals import orient_away_from, pca_normals  # noqa: F401
from splatreg.solvers.base import evaluate  # noqa: F401
from splatreg.solvers.lm import lm_params, lm_solve  # noqa: F401
from splatreg.solvers.backends import whitened_residuals  # noqa: F401
from splatreg.search.index import knn_query, nearest  # noqa: F401
from splatreg.pipelines.batch import lm_solve_batch, pairs_mesh, stack_objectives  # noqa: F401
from splatreg.pipelines.batch import register_batch_fn as register_batch  # noqa: F401  (pure batched solve)
from splatreg.pipelines.diffreg import register_fn as register  # noqa: F401  (implicit-gradient solve)
from splatreg.solvers.pose_graph import edge_jacobians, edge_residuals, solve_pose_graph  # noqa: F401
from splatreg.residuals.image_ops import dssim_map, fit_exposure, gaussian_blur  # noqa: F401
from splatreg.render.cameras import source_cameras  # noqa: F401
from splatreg.geometry.fpfh import fpfh_features, pair_features, spfh_histograms  # noqa: F401
from splatreg.init.ransac import (  # noqa: F401  (correspondences + vmapped hypothesis scoring)
    distinct_best, edge_consistent, match_features, ransac_hypotheses, score_hypotheses,
)
