"""The one ambiguity decision (splatreg.init.ambiguity) that the global sweep, the feature
registrars and estimate_object_pose share."""

import math

import numpy as np
from scipy.spatial.transform import Rotation

from splatreg.init.ambiguity import decide, rotation_gaps_deg, runner_up


def _rots(deg):
    return Rotation.from_euler("z", np.asarray(deg)[:, None], degrees=True).as_matrix()


def test_decide_margin_and_ratio():
    assert decide(1.0, math.inf, 1.05) == (False, 1.0)  # no runner-up: confident
    amb, conf = decide(1.0, 1.04, 1.05)
    assert amb and math.isclose(conf, 1 - 1 / 1.04)
    amb, conf = decide(1.0, 2.0, 1.05)
    assert not amb and math.isclose(conf, 0.5)
    assert decide(0.0, 0.0, 1.05) == (True, 0.0)  # an exact tie at zero
    assert decide(float("nan"), 1.0, 1.05) == (True, 0.0)  # a score that could not be computed
    assert decide(1.0, float("nan"), 1.05) == (True, 0.0)


def test_runner_up_is_the_best_distinct_candidate():
    R = _rots([0.0, 5.0, 40.0, 90.0])
    score = np.array([1.0, 1.01, 3.0, 2.0])
    r, gaps = runner_up(R, score, 0, gap_deg=25.0)
    np.testing.assert_allclose(gaps, [0, 5, 40, 90], atol=1e-6)
    assert r == 3  # 5 deg is the same basin; of 40 and 90 deg, the lower score
    assert runner_up(R[:2], score[:2], 0, gap_deg=25.0)[0] is None
    # a translation gap makes the 5 deg candidate distinct too
    t = np.array([[0, 0, 0], [1.0, 0, 0], [0, 0, 0], [0, 0, 0]])
    assert runner_up(R, score, 0, 25.0, t, gap_trans=0.5)[0] == 1
    # infinite scores among the distinct ones: the pick stays among them
    assert runner_up(R, np.array([1.0, 1.0, np.inf, np.inf]), 0, 25.0)[0] in (2, 3)


def test_rotation_gaps_match_scipy():
    rng = np.random.default_rng(0)
    Rs = Rotation.random(16, random_state=rng)
    ref = Rotation.random(random_state=rng)
    want = np.degrees((Rs.inv() * ref).magnitude())
    np.testing.assert_allclose(rotation_gaps_deg(Rs.as_matrix(), ref.as_matrix()), want,
                               atol=1e-6)
