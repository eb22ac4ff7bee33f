"""pipelines.pyramid: the thinned levels of a large pair and how register chains them."""
import numpy as np
import pytest

from splatreg import synthetic as syn
from splatreg.core import conditioning as cond
from splatreg.pipelines.pyramid import GROWTH, levels, seed_pose
from splatreg.pipelines.register import register
from splatreg.residuals import ICP, Prior


def _cp(n_t, n_s, seed=0):
    t, _, _ = syn.make_pair("asymmetric", n_t, seed=seed)
    s, _, _ = syn.make_pair("asymmetric", n_s, seed=seed + 1)
    return cond.condition_pair(t, s)


def _rows_of(sub, full):
    """Indices of ``sub``'s means among ``full``'s (every one must be found)."""
    f = {tuple(r): i for i, r in enumerate(np.asarray(full.means).tolist())}
    return np.array([f[tuple(r)] for r in np.asarray(sub.means).tolist()])


def test_levels_thin_each_cloud_to_a_ladder_of_rows():
    cp = _cp(5000, 1500)
    out = levels(cp, [ICP(point_to_plane=True)], rows=512)
    # 512 and 2048 rows (5000 >= 2 * 2048); 8192 would need 16384 rows
    assert [len(lv.target) for lv in out] == [512, 512 * GROWTH]
    assert [len(lv.source) for lv in out] == [512, 1500]  # a cloud already small is kept whole
    for lv in out:
        ids = _rows_of(lv.target, cp.target)
        assert len(np.unique(ids)) == len(ids) and np.all(np.diff(ids) > 0)  # distinct, in order
        assert lv.norm is cp.norm
    again = levels(cp, [ICP(point_to_plane=True)], rows=512)
    np.testing.assert_array_equal(np.asarray(again[0].target.means),  # seeded: the same rows
                                  np.asarray(out[0].target.means))


def test_no_levels_for_a_small_pair_or_a_term_without_a_search():
    cp = _cp(2000, 2000)
    assert levels(cp, [ICP()], rows=1024) == []  # 2000 < 2 * 1024
    assert len(levels(cp, [ICP()], rows=1000)) == 1
    assert levels(cp, [ICP(), Prior(np.eye(4))], rows=1000) == []
    assert levels(cp._replace(source=np.zeros((2000, 3))), [ICP()], rows=1000) == []


def test_seed_pose_chains_the_used_levels_and_skips_a_worse_one():
    calls = []
    T_a, T_b = np.diag([1.0, 1, 1, 1]), np.eye(4)
    T_a[0, 3], T_b[1, 3] = 1.0, 2.0
    answers = [(T_a, {"n_iters": 3, "worse_than_start": False}),
               (T_b, {"n_iters": 2, "worse_than_start": True}),
               (np.full((4, 4), np.nan), {"n_iters": 1})]

    def solve_level(level, T, warm):
        calls.append((level, T.copy(), warm))
        return answers[len(calls) - 1]

    T, used, records = seed_pose(solve_level, [_cp(300, 300)] * 3, np.eye(4))
    np.testing.assert_array_equal(T, T_a)  # the worse and the non-finite levels are not used
    assert used and [r["used"] for r in records] == [True, False, False]
    assert [c[2] for c in calls] == [False, True, True]  # warm after the first used level
    np.testing.assert_array_equal(calls[2][1], T_a)  # each level starts at the last used pose
    assert records[0]["rows"] == (300, 300) and records[0]["n_iters"] == 3
    T, used, records = seed_pose(lambda lv, T, w: answers[1], [_cp(300, 300)], np.eye(4))
    assert not used and np.array_equal(T, np.eye(4))


@pytest.mark.slow
def test_register_on_a_large_pair_runs_the_levels_and_recovers_the_pose():
    target, source, T_gt = syn.make_pair("room", 60000, rotation_deg=10.0, noise=0.001, seed=0)
    res = register(target, source)
    e = syn.pose_error(np.asarray(res.T), T_gt)
    assert res.converged and e["rot_deg"] < 0.05 and e["trans"] < 1e-3 * 8.3, e
    rec = res.info["pyramid"]
    assert [r["rows"] for r in rec] == [(24576, 24576)] and rec[0]["used"]
    assert "coarse_iters" not in res.info  # the full solve started warm
