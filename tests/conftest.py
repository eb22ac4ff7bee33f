"""Test environment: float64 enabled (kernels are also exercised with explicit float32 inputs)."""
import os
from pathlib import Path

import gc
import tempfile
import resource

import jax
import pytest

jax.config.update("jax_enable_x64", True)

# Compile time dominates the suite (a solve program takes seconds to compile, and every module
# drops its programs when it ends, below). A persistent compilation cache lets a later module, a
# second pytest-xdist worker and the CLI / notebook subprocesses load an identical program
# instead of recompiling it. The key is the whole program plus compile options and versions, so a
# hit is the same executable. SPLATREG_TEST_JAX_CACHE overrides the folder; "off" disables it.
_JAX_CACHE = os.environ.get("SPLATREG_TEST_JAX_CACHE") or str(
    Path(tempfile.gettempdir()) / f"splatreg-test-jax-cache-{os.getuid()}")
# splatreg's stored traced programs (splatreg/program_store.py) go under the same folder.
os.environ["SPLATREG_CACHE_DIR"] = _JAX_CACHE
if _JAX_CACHE != "off":
    os.environ["SPLATREG_TEST_JAX_CACHE"] = _JAX_CACHE
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _JAX_CACHE  # subprocesses inherit it
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
    os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"] = str(4 << 30)
    jax.config.update("jax_compilation_cache_dir", _JAX_CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_compilation_cache_max_size", 4 << 30)

# The suite compiles several hundred XLA programs in one process. A full run once died with a
# segfault inside an XLA compile (not reproducible on the module alone); give the main thread's
# stack room to grow (LLVM recurses deeply on large programs). Compiled programs stay in memory
# across modules (a later module reuses them without tracing again) until the worker holds
# _CLEAR_ABOVE bytes; then they are dropped (a run that kept every program segfaulted in an XLA
# compile at 6 GiB). Each module's data is collected when it finishes.
_soft, _hard = resource.getrlimit(resource.RLIMIT_STACK)
_want = 512 << 20
if _soft != resource.RLIM_INFINITY and _soft < _want:
    resource.setrlimit(resource.RLIMIT_STACK,
                       (_want if _hard == resource.RLIM_INFINITY else min(_want, _hard), _hard))


# pytest-xdist runs each file on one worker (--dist loadfile in pyproject.toml), so a file's
# programs compile once, not once per worker at the same time. Files are handed out in
# collection order; the heaviest go first so that no long file starts last.
_HEAVY_FIRST = ("test_register.py", "test_warm_nn.py", "test_batch.py", "test_align_features.py",
                "test_photometric.py", "test_residuals.py", "test_solvers.py",
                "test_spatial_index.py", "test_diffreg.py", "test_conditioning.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(Path(str(item.fspath)).name, len(rank)))


@pytest.fixture(autouse=True, scope="module")
def _collect_module_data():
    yield
    gc.collect()
    if _rss_bytes() > _CLEAR_ABOVE:
        jax.clear_caches()
        gc.collect()


_CLEAR_ABOVE = 2 << 30


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:  # pages: size resident shared ...
        return int(f.read().split()[1]) * resource.getpagesize()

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


def bunny_vertices(name: str):
    """``(N, 3)`` float32 vertices of a Stanford range scan (ASCII PLY, ``name`` with or without
    ``.ply``; the range grid is not read)."""
    import numpy as np

    path = require_data(BUNNY / (name if name.endswith(".ply") else name + ".ply"))
    with open(path, "rb") as f:
        n = None
        while (line := f.readline().strip()) != b"end_header":
            if line.startswith(b"element vertex"):
                n = int(line.split()[2])
        rows = b"".join(f.readline() for _ in range(n))
    return np.fromstring(rows, dtype=np.float64, sep=" ").reshape(n, 3).astype(np.float32)


BUNNY_POINTS = 7500  # every scan thinned to one size: the bunny gates share one compiled solve


def bunny_scan(name: str, n: int = BUNNY_POINTS):
    """A range scan thinned to ``n`` evenly strided vertices (each scan has 30-40k), as tiny
    isotropic Gaussians of radius 0.5 mm."""
    import numpy as np

    from splatreg.core.types import Gaussians

    v = bunny_vertices(name)
    p = v[np.linspace(0, len(v) - 1, n).astype(int)]
    return Gaussians(p, np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
                     np.full((n, 3), 5e-4, np.float32), np.zeros(n, np.float32))


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(0)
