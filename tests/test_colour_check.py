"""The colour check: aligned Gaussians that disagree in colour mark a pose as not converged."""

import dataclasses

import numpy as np
import pytest

from conftest import SPLATS, require_data
from splatreg.core.types import RegisterResult
from splatreg.geometry.sh import SH_C0
from splatreg.pipelines.colour_check import (
    COLOUR_MISMATCH_MAX, colour_mismatch, flag_colour_mismatch, rgb_of,
)
from splatreg.synthetic import make_pair, perturb_pose, pose_error, split_pair


def _flip_about_centroid(T, src):
    """``T`` composed with a 180 deg turn about z through the source's centroid."""
    c = np.asarray(src.means, np.float64).mean(0)
    F = np.eye(4)
    F[:3, :3] = np.diag([-1.0, -1.0, 1.0])
    F[:3, 3] = c - F[:3, :3] @ c
    return np.asarray(T, np.float64) @ F


def test_colour_mismatch_is_near_zero_at_the_truth_and_high_for_a_flip():
    tgt, src, T = make_pair("asymmetric", 4000, rotation_deg=20.0, noise=0.002, seed=3)
    assert abs(colour_mismatch(tgt, src, T, 0.9)) < 0.05
    assert colour_mismatch(tgt, src, _flip_about_centroid(T, src), 0.9) > COLOUR_MISMATCH_MAX


def test_colour_mismatch_ignores_a_change_of_exposure_between_captures():
    tgt, src, T = make_pair("asymmetric", 4000, rotation_deg=20.0, noise=0.002, seed=3)
    brighter = src.replace(colors=np.asarray(src.colors) * np.float32([1.2, 1.1, 0.9]) + 0.05)
    np.testing.assert_allclose(colour_mismatch(tgt, brighter, T, 0.9),
                               colour_mismatch(tgt, src, T, 0.9), atol=1e-12)
    assert colour_mismatch(tgt, brighter, _flip_about_centroid(T, src), 0.9) > COLOUR_MISMATCH_MAX


def test_colour_mismatch_needs_colour_that_varies():
    tgt, src, T = make_pair("asymmetric", 2000, seed=0)
    assert colour_mismatch(tgt.replace(colors=None), src, T) is None
    assert rgb_of(np.zeros((5, 3))) is None
    flat = tgt.replace(colors=np.full((len(tgt), 3), 0.4, np.float32))
    assert colour_mismatch(flat, src, T) is None
    # SH coefficients and RGB of the same colours agree
    rgb = rgb_of(tgt)
    sh = tgt.replace(colors=((rgb - 0.5) / SH_C0)[:, None, :].astype(np.float32))
    np.testing.assert_allclose(rgb_of(sh), rgb, atol=1e-5)


def test_flag_colour_mismatch_says_why_and_keeps_a_right_pose():
    tgt, src, T = make_pair("asymmetric", 3000, rotation_deg=15.0, seed=1)
    right = RegisterResult(T=T, scale=1.0, converged=True, info={"overlap_estimate": 0.9})
    kept = flag_colour_mismatch(right, tgt, src)
    assert kept.converged and kept.info["colour_mismatch"] < COLOUR_MISMATCH_MAX
    wrong = dataclasses.replace(right, T=_flip_about_centroid(T, src))
    flagged = flag_colour_mismatch(wrong, tgt, src)
    assert not flagged.converged and not flagged.info["converged"]
    assert "colour" in flagged.info["colour_check"]
    assert flagged.info["colour_mismatch"] > COLOUR_MISMATCH_MAX
    plain = RegisterResult(T=T, scale=1.0, converged=True, info={})
    assert flag_colour_mismatch(plain, tgt.replace(colors=None), src) is plain


@pytest.mark.parametrize("seed", [0, 1])
def test_real_splat_crops_near_start_converges_and_a_flip_is_flagged(seed):
    """Two overlapping crops (57 %) of the shared kacytran splat, disjoint Gaussians: from a
    start 5-10 deg off the default register lands within 2 deg and 1 % of the diagonal; from
    the 180 deg flip, where the geometry of this floater-heavy splat fits about as well, the
    colours expose the wrong pose and it is not converged."""
    from splatreg.io import load_ply
    from splatreg.pipelines.register import register

    g = load_ply(str(require_data(SPLATS["kacytran"])))
    tgt, src, T = split_pair(g, 0.7, noise=0.001, outliers=0.05, seed=seed)
    diag = float(np.linalg.norm(np.ptp(np.asarray(tgt.means), 0)))
    near = register(tgt, src, init=perturb_pose(T, (5.0, 10.0), (0.002 * diag, 0.005 * diag),
                                                seed=seed))
    e = pose_error(near.T, T)
    assert near.converged and e["rot_deg"] < 2.0 and e["trans"] < 0.01 * diag, e
    flip = register(tgt, src, init=_flip_about_centroid(T, src))
    assert pose_error(flip.T, T)["rot_deg"] > 90.0
    assert not flip.converged and flip.info["colour_mismatch"] > COLOUR_MISMATCH_MAX
