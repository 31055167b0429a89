"""`snakemake --report` on the synthetic study: one self-contained HTML page holding every paper
output (tables and both figure files) with its caption, and the workflow description."""
import json

import pytest

from earlywarn.config import REPO_ROOT, load_config, study_config
from earlywarn.paper import registry
from offline_fixtures import _BUILT, built_study, snakemake


@pytest.fixture(scope="module")
def report():
    work = built_study()
    res = snakemake(work, "--report", str(work / "report.html"), configfile=_BUILT["config"])
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    return " ".join((work / "report.html").read_text().split())


def test_report_holds_every_output_with_its_caption(report):
    cfg = load_config(study_config(REPO_ROOT / "config.yaml", [_BUILT["config"]]))   # as the workflow layers them
    outs = registry.outputs(cfg)
    assert "tab_layer_performance_heldout" in outs and len(outs) >= 9
    for name, out in outs.items():
        for f in out.files():
            assert f in report, f
        caption = (REPO_ROOT / "workflow" / "report" / out.caption_file).read_text().split()
        assert json.dumps(" ".join(caption[:8]))[1:-1] in report, name   # its caption (JSON-escaped there)
    assert "Do a vision-language-action policy" in report                  # workflow.rst
