"""earlywarn audit's pre-registration check, in a temporary git repository (real git): the commit
that added paper_outputs/PREREGISTRATION.md must precede every pre-registered shard's commit, and
the file must not change after it."""
import io
import json
import subprocess

import pytest

from earlywarn import preregistration
from earlywarn.traces.shard import sha256_file

COLS = {"preocc": {"seed": 20, "resets": [3000, 3080], "placement": "fresh", "shifts": ["occlusion"],
                   "preregistered": True},
        "main": {"seed": 7, "resets": [0, 20], "shifts": ["clean", "occlusion"]}}


def git(repo, *args):
    return subprocess.run(["git", *args], cwd=repo, check=True, capture_output=True, text=True).stdout.strip()


def commit(repo, path, text, msg):
    f = repo / path
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text(text)
    git(repo, "add", path)
    git(repo, "commit", "-q", "-m", msg)
    return git(repo, "rev-parse", "HEAD")


@pytest.fixture
def repo(tmp_path):
    r = tmp_path / "repo"
    r.mkdir()
    git(r, "init", "-q")
    git(r, "config", "user.email", "t@example.com")
    git(r, "config", "user.name", "t")
    commit(r, "src/code.py", "x = 1\n", "code")
    return r


def study(repo, shard_commit, seed=20):
    """A paper output whose record reaches one shard (seed ``seed``) rolled out at ``shard_commit``."""
    shard = repo / f"results/rollouts/minivla/occlusion/task0/seed{seed}"
    shard.mkdir(parents=True, exist_ok=True)
    (shard / "manifest.json").write_text(json.dumps({"seed": seed, "git": {"commit": shard_commit, "dirty": False}}))
    out = repo / "paper_outputs" / "tab_x.tex"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("table\n")
    man = f"results/rollouts/minivla/occlusion/task0/seed{seed}/manifest.json"
    rec = {"outputs": {"paper_outputs/tab_x.tex": sha256_file(out)}, "inputs": {man: sha256_file(repo / man)},
           "config": {"collections": COLS}, "git": {"commit": shard_commit, "dirty": False}, "rule": "paper"}
    (repo / "paper_outputs" / "tab_x.tex.prov.json").write_text(json.dumps(rec))
    return out


def run_audit(repo, out, monkeypatch):
    from earlywarn.cli import audit

    monkeypatch.chdir(repo)
    buf = io.StringIO()
    rc = audit(out.relative_to(repo), out=buf)
    return rc, [l for l in buf.getvalue().splitlines() if l.startswith("PREREG")]


def test_passes_when_the_preregistration_precedes_the_shard(repo, monkeypatch):
    commit(repo, preregistration.FILE, "H1 ...\n", "prereg")
    c = commit(repo, "src/code.py", "x = 2\n", "faster step")
    rc, lines = run_audit(repo, study(repo, c), monkeypatch)
    assert rc == 0 and lines == []


def test_fails_when_the_file_is_edited_after_the_shard(repo, monkeypatch):
    commit(repo, preregistration.FILE, "H1 ...\n", "prereg")
    c = commit(repo, "src/code.py", "x = 2\n", "code")
    commit(repo, preregistration.FILE, "H1 ... (amended)\n", "edit the hypotheses")
    rc, lines = run_audit(repo, study(repo, c), monkeypatch)
    assert rc == 1 and len(lines) == 1
    assert "seed20" in lines[0] and "changed after the shard's commit" in lines[0]


def test_fails_when_the_working_copy_differs(repo, monkeypatch):
    commit(repo, preregistration.FILE, "H1 ...\n", "prereg")
    c = git(repo, "rev-parse", "HEAD")
    (repo / preregistration.FILE).write_text("H1 ... (not committed)\n")
    rc, lines = run_audit(repo, study(repo, c), monkeypatch)
    assert rc == 1 and "working copy" in lines[0] and "seed20" in lines[0]


def test_fails_when_the_shard_precedes_the_preregistration(repo, monkeypatch):
    early = git(repo, "rev-parse", "HEAD")
    commit(repo, preregistration.FILE, "H1 ...\n", "prereg")
    rc, lines = run_audit(repo, study(repo, early), monkeypatch)
    assert rc == 1 and len(lines) == 1
    assert "seed20" in lines[0] and "does not descend" in lines[0]


def test_fails_when_there_is_no_preregistration_and_ignores_other_collections(repo, monkeypatch):
    c = git(repo, "rev-parse", "HEAD")
    rc, lines = run_audit(repo, study(repo, c), monkeypatch)
    assert rc == 1 and "never committed" in lines[0]
    rc, lines = run_audit(repo, study(repo, c, seed=7), monkeypatch)     # main is not pre-registered
    assert lines == []


def test_problems_names_each_shard():
    assert preregistration.preregistered_seeds(COLS) == {20: "preocc"}
    assert preregistration.problems({"a": {"seed": 7}}, COLS, ".") == []


def test_the_scene_leak_check_covers_the_preregistered_sets():
    """As for fresh: demonstrations (or DAgger rounds) on a pre-registered set's placement seeds
    are refused at parse time."""
    from earlywarn.config import ConfigError, load_config

    cfg = load_config()
    assert {n for n, c in cfg["collections"].items() if c.get("preregistered")} == {"preocc", "prepersist", "preclean"}
    for name in ("preocc", "prepersist", "preclean"):
        lo = cfg["collections"][name]["resets"][0]
        with pytest.raises(ConfigError, match=f"overlaps collections.{name}.resets"):
            load_config(overrides={"demos": {"placements": [lo, lo + 5]}})
        with pytest.raises(ConfigError, match=f"overlaps collections.{name}.resets"):
            load_config(overrides={"train": {"dagger": {"rounds": 1, "placements": [lo + 1, lo + 2]}}})
