"""Test environment: float64 enabled (kernels are also exercised with explicit float32 inputs)."""
import os
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)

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
