"""Every caption names where its monitors were fitted and evaluated (in-sample or held out) and
which interval it shows: read from every table the DAG built on the synthetic study (the LaTeX
``\\caption``) and from every figure's report caption (``workflow/report/<name>.rst``)."""
import re
from pathlib import Path

from earlywarn.paper.registry import outputs
from earlywarn.paper.tables import INTERVAL_WORDS, SPLIT_WORDS
from offline_fixtures import ROOT, built_study

SPLITS = tuple(w.lower() for w in SPLIT_WORDS)
INTERVALS = tuple(w.lower() for w in INTERVAL_WORDS)
#: the words of a resampling an interval's caption must name (bootstrap.RESAMPLE_WORDS)
KINDS = ("these tasks", "tasks like these", "episodes resampled", "over episodes")


def _caption(tex: str) -> str:
    m = re.search(r"\\caption\{(.*)\}\s*\n\s*\\label", tex, re.S)
    assert m, tex[:300]
    return m.group(1).lower().replace("\\,", " ")


def test_every_table_caption_names_its_split_and_interval():
    work = built_study()
    tabs = sorted((work / "paper_outputs").glob("*.tex"))
    assert len(tabs) >= 15, [t.name for t in tabs]
    for t in tabs:
        cap = _caption(t.read_text())
        assert any(w in cap for w in SPLITS), (t.name, cap[:400])
        assert any(w in cap for w in INTERVALS), (t.name, cap[:400])
        if "bootstrap intervals" in cap:
            assert any(k in cap for k in KINDS), (t.name, cap[-400:])
    print(f"\n{len(tabs)} table captions read")


def test_every_figure_caption_names_its_split_and_interval():
    figs = [o for o in outputs().values() if "tex" not in o.exts and "csv" not in o.exts]
    assert len(figs) >= 6, [o.name for o in figs]
    for o in figs:
        cap = (ROOT / "workflow" / "report" / o.caption_file).read_text().lower()
        assert any(w in cap for w in ("held out", "in-sample", "seen and unseen")), (o.name, cap)
        assert "interval" in cap or "no intervals" in cap, (o.name, cap)


def test_the_heldout_layer_table_says_what_it_resamples():
    tex = (built_study() / "paper_outputs" / "tab_layer_performance_heldout.tex").read_text()
    cap = _caption(tex)
    assert "episode-bootstrap" not in cap and "these tasks" in cap and "held out" in cap
    assert Path(ROOT / "workflow" / "report" / "tab_added_value.rst").is_file()
