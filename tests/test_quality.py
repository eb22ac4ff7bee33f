"""Quality policy: presets, scaled floats, "auto" memory reading, chunk fitting, errors."""
import dataclasses

import pytest

from splatreg import quality as qm
from splatreg.quality import QualityConfig, resolve_quality

GiB = 2**30


@pytest.fixture
def free(monkeypatch):
    """Pin the free-memory probe to a chosen value (bytes)."""
    box = {"bytes": 64 * GiB}
    monkeypatch.setattr(qm, "_free_memory", lambda device: (box["bytes"], "cpu"))
    return box


def test_full_and_none_are_full_accuracy(free):
    for q in ("full", None, " Full "):
        cfg = resolve_quality(q, target_anchors=20000, source_anchors=20000)
        assert cfg.n_points is None and cfg.label == "full"
        assert (cfg.knn, cfg.max_iters, cfg.refine_iters) == (16, 50, 30)
    full = QualityConfig()  # the documented defaults
    assert full.n_points is None and full.label == "full"
    assert (full.jac_row_chunk, full.sdf_chunk_size) == (32768, 2048)
    assert (full.knn, full.max_iters, full.refine_iters) == (16, 50, 30)


def test_presets_bound_the_sample_and_order_the_knobs(free):
    full = resolve_quality("full")
    bal = resolve_quality("balanced")
    low = resolve_quality("low")
    assert bal.label == "balanced" and low.label == "low"
    assert low.n_points < bal.n_points
    assert low.max_iters < bal.max_iters < full.max_iters
    assert low.knn < bal.knn < full.knn
    assert low.sdf_chunk_size <= bal.sdf_chunk_size <= full.sdf_chunk_size


def test_float_scales_with_the_source_and_is_monotone(free):
    assert resolve_quality(1.0).n_points is None
    half = resolve_quality(0.5, source_anchors=20000)
    assert half.n_points == 10000 and half.label == "0.50"
    ns = [resolve_quality(q, source_anchors=50000).n_points for q in (0.1, 0.3, 0.6, 0.9)]
    assert ns == sorted(ns) and len(set(ns)) == 4
    iters = [resolve_quality(q).max_iters for q in (0.0, 0.5, 0.99)]
    assert iters == sorted(iters)
    assert resolve_quality(0.0).n_points == qm._MIN_N_POINTS
    assert resolve_quality(1).n_points is None  # ints 0 / 1 are floats of the range


def test_auto_reads_memory_full_when_roomy_scaled_when_small(free):
    free["bytes"] = 64 * GiB
    roomy = resolve_quality("auto", target_anchors=20000, source_anchors=20000)
    assert roomy.n_points is None
    assert roomy.label.startswith("auto:cpu") and roomy.label.endswith("full")
    free["bytes"] = 200 * 2**20  # 200 MiB
    small = resolve_quality("auto", target_anchors=100_000, source_anchors=1_000_000)
    assert small.n_points is not None and small.n_points < 1_000_000
    assert small.label.startswith("auto:cpu 0.2GiB-free -> 0.")


def test_chunks_always_fitted_to_memory(free):
    free["bytes"] = 64 * GiB
    big = resolve_quality("full", target_anchors=100_000)
    free["bytes"] = 64 * 2**20
    tight = resolve_quality("full", target_anchors=1_000_000)
    assert tight.n_points is None  # accuracy untouched
    assert tight.sdf_chunk_size < big.sdf_chunk_size
    assert tight.sdf_chunk_size >= qm._MIN_CHUNK and tight.jac_row_chunk >= qm._MIN_CHUNK
    for v in (tight.sdf_chunk_size, tight.jac_row_chunk):
        assert v & (v - 1) == 0  # powers of two


def test_config_passes_through_unchanged(free):
    cfg = QualityConfig(n_points=123, jac_row_chunk=7, sdf_chunk_size=5, knn=4, label="mine")
    assert resolve_quality(cfg) is cfg
    hash(cfg)  # static configuration for the solver


@pytest.mark.parametrize("bad", ["fast", "", 1.5, -0.1, float("nan"), True, [0.5], object()])
def test_bad_quality_raises_naming_the_choices(bad, free):
    with pytest.raises(ValueError, match="'full', 'balanced', 'low', 'auto'"):
        resolve_quality(bad)


def test_bad_counts_and_fields_raise():
    with pytest.raises(ValueError, match="target_anchors"):
        resolve_quality("full", target_anchors=-1)
    with pytest.raises(ValueError, match="source_anchors"):
        resolve_quality("full", source_anchors=2.5)
    with pytest.raises(ValueError, match="knn"):
        QualityConfig(knn=1)
    with pytest.raises(ValueError, match="n_points"):
        QualityConfig(n_points=0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        QualityConfig().knn = 5


def test_memory_probes_read_host_and_device():
    assert qm._host_free_memory() > 0

    class FakeGPU:
        platform = "gpu"

        def memory_stats(self):
            return {"bytes_limit": 8 * GiB, "bytes_in_use": 2 * GiB}

    assert qm._free_memory(FakeGPU()) == (6 * GiB, "gpu")

    class NoStats(FakeGPU):
        def memory_stats(self):
            return None

    b, where = qm._free_memory(NoStats())
    assert b > 0 and where == "gpu"  # falls back to host memory
    cfg = resolve_quality("auto", device=FakeGPU(), target_anchors=1000, source_anchors=1000)
    assert cfg.label.startswith("auto:gpu 6.0GiB-free")
    with pytest.raises(ValueError, match="no JAX device"):
        resolve_quality("auto", device="tpu_that_does_not_exist")
