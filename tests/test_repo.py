"""Repository-level checks: lint, import layers, and the inspection notebook executes."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests import layers

ROOT = Path(__file__).resolve().parents[1]


def test_layers_run_one_way_without_circles():
    """eval -> train -> packline at any depth, and no module circle."""
    g = layers.graph(ROOT)
    assert len(g) > 40 and sum(map(len, g.values())) > 100  # the whole tree was read
    assert layers.upward(g) == []
    assert layers.circles(g) == []


def _copy(tmp_path: Path) -> Path:
    for top in layers.LAYERS:
        shutil.copytree(ROOT / top, tmp_path / top, ignore=shutil.ignore_patterns("data"))
    return tmp_path


@pytest.mark.parametrize(
    "file, line",
    [
        ("packline/belts.py", "from train import config"),  # module level
        ("packline/timing.py", "def f():\n    from eval.replay import evaluate\n"),  # in a def
        ("train/losses.py", "import importlib\nimportlib.import_module('eval.tables')"),
        ("packline/reward.py", "from ..train import normalize"),  # relative, up a layer
    ],
)
def test_a_planted_upward_import_is_found(tmp_path, file, line):
    root = _copy(tmp_path)
    path = root / file
    path.write_text(path.read_text() + "\n" + line + "\n")
    found = layers.upward(layers.graph(root))
    assert found and all(a == file[:-3].replace("/", ".") for a, _ in found), found


def test_a_planted_circle_is_found(tmp_path):
    root = _copy(tmp_path)
    tables = root / "eval" / "tables.py"  # eval.compare imports eval.tables
    tables.write_text(tables.read_text() + "\ndef f():\n    from eval import compare\n")
    assert layers.circles(layers.graph(root)) == [["eval.compare", "eval.tables"]]
    assert layers.upward(layers.graph(root)) == []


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


def _headline_rows(text: str) -> list[list[str]]:
    """The cells of the README's headline table (the section under '## Headline')."""
    part = text.split("## Headline", 1)[1].split("\n## ", 1)[0]
    rows = [r for r in part.splitlines() if r.startswith("| `")]
    return [[c.strip() for c in r.strip("|").split("|")] for r in rows]


def test_readme_is_a_front_door_whose_headline_comes_from_results():
    """At most 200 lines, and every headline number equals the results file it cites."""
    from eval import tables

    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    rows = _headline_rows(text)
    names = ["rl", "counterff:fb", "counterff", "baseline", "bound"]
    assert [r[0].split("`")[1] for r in rows] == names
    for row in rows:
        cited = row[-1].split("(", 1)[1].rstrip(")")
        doc = json.loads((ROOT / cited).read_text())
        assert row[1:-1] == tables.headline(doc["scenarios"]), cited
        assert len(doc["scenarios"]) == 7


def test_every_docs_link_resolves():
    """The README's and the guides' relative links point at files that exist."""
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#]+)\)", page.read_text()):
            if "://" in target:
                continue
            assert (page.parent / target).exists(), f"{page.name}: {target}"


def test_the_slowest_first_order_names_existing_test_files():
    """tests/conftest.py's scheduling order names files that exist (a renamed file would
    silently lose its place at the front)."""
    from tests import conftest

    assert len(set(conftest.SLOWEST_FIRST)) == len(conftest.SLOWEST_FIRST)
    for path in conftest.SLOWEST_FIRST:
        assert (ROOT / path).is_file(), path
