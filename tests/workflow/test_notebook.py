"""The notebook runs headless (nbclient, the venv's own kernel): on the synthetic study it shows a
shard, the metric tables and the layer figure; on a checkout without results it says what to run."""
import nbformat
from nbclient import NotebookClient

from earlywarn.config import REPO_ROOT
from offline_fixtures import built_study

NOTEBOOK = REPO_ROOT / "notebooks" / "explore_traces.ipynb"


def _run(root, monkeypatch):
    monkeypatch.setenv("EARLYWARN_ROOT", str(root))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(root)}}).execute()
    outs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outs if o.get("output_type") == "error"]
    text = "".join(o.get("text", "") + str(o.get("data", {}).get("text/plain", "")) for o in outs)
    return outs, text


def test_runs_on_the_synthetic_study(monkeypatch):
    outs, text = _run(built_study(), monkeypatch)
    assert "shards under" in text and "failure_kind" in text
    assert "results/metrics/minivla/K5/matched_reset.parquet" in text
    assert "results/bootstrap/minivla/K5/heldout.parquet" in text
    assert sum("image/png" in o.get("data", {}) for o in outs) >= 2      # the norm plot and the layer figure


def test_without_results_it_says_what_to_run(tmp_path, monkeypatch):
    _, text = _run(tmp_path, monkeypatch)
    assert "No rollout shards" in text and "make study" in text
