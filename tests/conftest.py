"""Test environment: float64 enabled (kernels are also exercised with explicit float32 inputs)."""
import os
from pathlib import Path

import gc
import resource

import jax
import pytest

jax.config.update("jax_enable_x64", True)

# The suite compiles several hundred XLA programs in one process. A full run once died with a
# segfault inside an XLA compile (not reproducible on the module alone); give the main thread's
# stack room to grow (LLVM recurses deeply on large programs) and drop every module's compiled
# programs when it finishes.
_soft, _hard = resource.getrlimit(resource.RLIMIT_STACK)
_want = 512 << 20
if _soft != resource.RLIM_INFINITY and _soft < _want:
    resource.setrlimit(resource.RLIMIT_STACK,
                       (_want if _hard == resource.RLIM_INFINITY else min(_want, _hard), _hard))


@pytest.fixture(autouse=True, scope="module")
def _fresh_compile_caches():
    yield
    jax.clear_caches()
    gc.collect()

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SPLATS = {
    "donut": DATA / "3dgs" / "donut" / "fused.ply",
    "kacytran": DATA / "3dgs" / "kacytran1122_try_iter7000" / "point_cloud.ply",
    "fruit": DATA / "3dgs" / "supersplat_fruit_drops_minimal" / "fruit_drops_minimal.ply",
}
BUNNY = DATA / "stanford_bunny"


def require_data(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared test data not found: {path}")
    return path


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(0)
