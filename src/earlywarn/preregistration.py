"""The pre-registration's order in git: every shard of a pre-registered collection
(``collections.<name>.preregistered``) must be rolled out after ``paper_outputs/PREREGISTRATION.md``
was committed, and the file must not change afterwards.

For each such shard (its collection found by the seed its manifest records), with ``P`` the commit
that first added the file and ``C`` the commit the shard's manifest names:

* ``P`` is an ancestor of ``C`` (``git merge-base --is-ancestor P C``: the hypotheses were committed
  before the rollout);
* no commit after ``C`` touches the file (``git log C..HEAD -- FILE`` is empty) and the working copy
  equals its text at ``C`` (``git diff --quiet C -- FILE``). Checked for every shard, this holds for
  the earliest one: the file has not changed since the first pre-registered shard was rolled out.

:func:`problems` returns one line per failing shard (its path and the reason); ``earlywarn audit``
prints them and exits 1.
"""
from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Mapping

FILE = "paper_outputs/PREREGISTRATION.md"


def _git(repo, *args) -> subprocess.CompletedProcess:
    return subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True, timeout=30)


def preregistered_seeds(collections: Mapping[str, Mapping]) -> dict[int, str]:
    """{seed: collection name} of the collections marked ``preregistered``."""
    return {int(c["seed"]): n for n, c in (collections or {}).items()
            if c.get("preregistered") and "seed" in c}


def first_commit(repo, path: str = FILE) -> str | None:
    """The commit that first added ``path`` (None if no commit did)."""
    r = _git(repo, "log", "--diff-filter=A", "--format=%H", "--reverse", "--", path)
    lines = r.stdout.split() if r.returncode == 0 else []
    return lines[0] if lines else None


def shard_problem(repo, label: str, commit: str | None, prereg: str | None, path: str = FILE) -> str | None:
    """The reason shard ``label`` (rolled out at ``commit``) breaks the pre-registration's order, or None."""
    name = Path(path).name
    if prereg is None:
        return f"{label}: {path} was never committed, so the shard cannot follow it"
    if not commit:
        return f"{label}: its manifest names no git commit"
    if _git(repo, "cat-file", "-e", f"{commit}^{{commit}}").returncode != 0:
        return f"{label}: its commit {commit[:12]} is not in this repository"
    anc = _git(repo, "merge-base", "--is-ancestor", prereg, commit)
    if anc.returncode != 0:
        return (f"{label}: its commit {commit[:12]} does not descend from {prereg[:12]}, the commit that added "
                f"{name} (rolled out before the pre-registration)")
    later = _git(repo, "log", "--format=%h", f"{commit}..HEAD", "--", path).stdout.split()
    if later:
        return f"{label}: {name} changed after the shard's commit {commit[:12]} (in {', '.join(later)})"
    if _git(repo, "diff", "--quiet", commit, "--", path).returncode != 0:
        return f"{label}: the working copy of {name} differs from its text at the shard's commit {commit[:12]}"
    return None


def problems(manifests: Mapping[str, Mapping], collections: Mapping[str, Mapping], repo,
             path: str = FILE) -> list[str]:
    """One line per shard of a pre-registered collection that breaks the order (module docstring);
    ``manifests`` {shard label: its manifest.json}."""
    seeds = preregistered_seeds(collections)
    todo = {lab: m for lab, m in manifests.items() if m.get("seed") is not None and int(m["seed"]) in seeds}
    if not todo:
        return []
    prereg = first_commit(repo, path)
    out = []
    for lab in sorted(todo):
        p = shard_problem(repo, lab, (todo[lab].get("git") or {}).get("commit"), prereg, path)
        if p:
            out.append(p)
    return out
