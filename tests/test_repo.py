"""Repository-level checks: lint, and the inspection notebook executes."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_clean():
    ruff = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    out = subprocess.run(
        [ruff, "check", "packline", "train", "eval", "tests"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stdout + out.stderr


# The notebook's short setting: a minute of each trace (its parameters cell holds the full one).
SHORT = "TRACE_SECONDS = 60\nSTOPPAGE_SECONDS = 60\nINSTANTS = 2\nFIGURES = {figures!r}\n"


def test_notebook_runs(tmp_path):
    """The inspection notebook executes on the short setting and draws its figures."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(ROOT / "notebooks" / "inspect_policy.ipynb", as_version=4)
    tags = [c.metadata.get("tags", []) for c in nb.cells]
    at = next(i for i, t in enumerate(tags) if "parameters" in t)
    nb.cells.insert(at + 1, nbformat.v4.new_code_cell(SHORT.format(figures=str(tmp_path))))
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()  # raises CellExecutionError on any cell's error
    text = "".join(o.get("text", "") for c in nb.cells for o in c.get("outputs", []))
    assert "rl: performance" in text and "baseline: performance" in text and "stoppage_7" in text
    (response,) = [c for c in nb.cells if "response" in c.metadata.get("tags", [])]
    assert any("image/png" in o.get("data", {}) for o in response.outputs)
    assert (tmp_path / "response.png").stat().st_size > 20_000
    assert len(list(tmp_path.glob("figure_*.png"))) == 2
