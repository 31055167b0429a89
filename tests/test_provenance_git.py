"""provenance.git_state: the commit and whether the checkout's sources differ from it."""
import subprocess

from earlywarn.provenance import git_state


def _git(repo, *args):
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=repo, check=True,
                   capture_output=True)


def test_rebuilt_paper_outputs_do_not_make_the_checkout_dirty_but_sources_do(tmp_path):
    (tmp_path / "paper_outputs").mkdir()
    (tmp_path / "paper_outputs" / "tab.tex").write_text("old\n")
    (tmp_path / "config.yaml").write_text("a: 1\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", "-A")
    _git(tmp_path, "commit", "-qm", "x")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True, text=True).stdout.strip()
    assert git_state(tmp_path) == {"commit": head, "dirty": False}
    (tmp_path / "paper_outputs" / "tab.tex").unlink()                # Snakemake removes it before the job
    (tmp_path / "untracked.txt").write_text("x\n")
    assert git_state(tmp_path)["dirty"] is False
    (tmp_path / "paper_outputs" / "tab.tex").write_text("new\n")
    assert git_state(tmp_path)["dirty"] is False
    (tmp_path / "config.yaml").write_text("a: 2\n")
    assert git_state(tmp_path) == {"commit": head, "dirty": True}
