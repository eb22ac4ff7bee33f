"""notebooks/quickstart.ipynb runs top to bottom (nbclient, python3 kernel) and recovers the pose."""
import re
from pathlib import Path

import pytest

from conftest import SPLATS, require_data

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "notebooks" / "quickstart.ipynb"


def _text(nb):
    out = []
    for cell in nb.cells:
        for o in cell.get("outputs", []):
            if o.get("output_type") == "stream":
                out.append(o["text"])
            elif "data" in o and "text/plain" in o["data"]:
                out.append(o["data"]["text/plain"])
    return "".join(out)


@pytest.mark.slow  # a subprocess running the whole notebook
def test_quickstart_notebook_executes_and_registers():
    require_data(SPLATS["fruit"])
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(REPO)}})
    client.execute()
    text = _text(nb)
    m = re.search(r"rotation error: ([0-9.eE+-]+) deg", text)
    assert m, text
    assert float(m.group(1)) < 0.5
    assert re.search(r"fused: \d+ Gaussians", text), text
    pngs = [o for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(pngs) == 1  # the before / after figure
