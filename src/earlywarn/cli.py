"""The ``earlywarn`` command.

``earlywarn --version`` prints the package version and the commit of the checkout it runs from.

``earlywarn audit paper_outputs/<name>.tex`` reads the output's provenance sidecar
(``<name>.tex.prov.json``), checks that the output itself and every input file still have the
recorded sha256, follows inputs that have their own sidecar (``<file>.prov.json``, written by
every offline stage) back to the trace shards, checks each shard's ``manifest.json`` (and, for an
imported shard, the source files its manifest names, against their sha256) and (with
``--shards``) every file of the shard against the manifest's checksums and the trace contract
(:func:`earlywarn.traces.contract.shard_problems`: every column of every file, one line per
problem), and prints which trace shards the numbers (and, for tables, each row) came from. For
the shards of a pre-registered collection (``collections.<name>.preregistered``) it also checks the
pre-registration's order in git (:mod:`earlywarn.preregistration`: the commit that added
``paper_outputs/PREREGISTRATION.md`` is an ancestor of the shard's commit, and the file has not
changed since; one ``PREREG`` line per failing shard). Exit status 0 when everything
matches, 1 when something changed or is missing (or the order is broken), 2 when there is no
provenance record.

``earlywarn runtimes`` reads the rules' benchmark files (``logs/benchmark/<rule>/<job>.tsv``) of a
study run and prints the wall time per stage, the job and CPU time, peak memory and the cost per
rollout step as a Markdown table (:mod:`earlywarn.runtimes`); ``--md FILE`` also writes it.

``earlywarn stages`` prints the stage table (:data:`earlywarn.pipeline.STAGES`: every stage, what
it reads and writes, its config keys, resources and cluster group) as Markdown.

``earlywarn synthetic ROOT`` writes synthetic contract-format shards (see
:mod:`earlywarn.traces.synthetic`).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _prov_of(path: Path) -> Path:
    from earlywarn.stages import prov_path

    return prov_path(path)


def _resolve(p: str, bases: list[Path]) -> Path:
    """A recorded (possibly relative) path, resolved against the first base where it exists."""
    pp = Path(p)
    if pp.is_absolute():
        return pp
    for b in bases:
        if (b / pp).exists():
            return b / pp
    return bases[0] / pp


class Audit:
    def __init__(self, out=sys.stdout, check_shards: bool = False):
        self.out = out
        self.check_shards = check_shards
        self.problems: list[str] = []
        self.seen: set[Path] = set()
        self.checked: set[tuple[str, str]] = set()
        self.shards: set[str] = set()
        self.checked_shards: set[str] = set()
        self.shard_dirs: dict[str, Path] = {}

    def say(self, status: str, what: str) -> None:
        print(f"{status:8s} {what}", file=self.out)
        if status not in ("ok", "shard", "row", "info"):
            self.problems.append(f"{status} {what}")

    def file(self, path: Path, want: str, label: str) -> None:
        from earlywarn.traces.shard import sha256_file

        key = (str(path.resolve()) if path.exists() else str(path), want)
        if key in self.checked:
            return
        self.checked.add(key)
        if not path.is_file():
            self.say("MISSING", f"{label}")
        elif sha256_file(path) != want:
            self.say("CHANGED", f"{label} (sha256 differs from the record)")
        else:
            self.say("ok", label)

    def shard(self, shard_dir: Path, label: str) -> None:
        """With ``--shards``: every file of the shard against its manifest's checksums and the
        trace contract (:func:`earlywarn.traces.contract.shard_problems`), one line per problem."""
        from earlywarn.traces.contract import shard_problems

        self.shards.add(label)
        self.shard_dirs[label] = Path(shard_dir)
        man = shard_dir / "manifest.json"
        if man.is_file():          # an imported shard: the source files it was read from
            for f, h in sorted(json.loads(man.read_text()).get("source", {}).get("files", {}).items()):
                self.file(_resolve(f, [Path.cwd(), shard_dir]), h, f"{f} (source of {label})")
        key = str(Path(shard_dir).resolve())
        if not self.check_shards or key in self.checked_shards:     # each shard once, however many records name it
            return
        self.checked_shards.add(key)
        problems = list(shard_problems(shard_dir))
        for p in problems:
            self.say("CHANGED" if "checksum" in p else "INVALID", f"{label}: {p}")
        if not problems:
            self.say("ok", f"{label}/* (every file matches manifest.json and the trace contract)")

    def output(self, out_path: Path, depth: int = 0) -> dict | None:
        prov = _prov_of(out_path)
        if prov in self.seen:
            return None
        self.seen.add(prov)
        if not prov.is_file():
            if depth == 0:
                return None
            self.say("info", f"{out_path} has no provenance record")
            return None
        rec = json.loads(prov.read_text())
        bases = [Path.cwd()] + ([Path(rec["workdir"])] if rec.get("workdir") else [])
        for o, h in rec.get("outputs", {}).items():
            self.file(_resolve(o, bases), h, f"{o} (output of rule {rec.get('rule')})")
        for p, h in sorted(rec.get("inputs", {}).items()):
            rp = _resolve(p, bases)
            self.file(rp, h, p)
            if rp.name == "manifest.json":
                self.shard(rp.parent, str(Path(p).parent))
            elif not p.endswith(".py"):
                self.output(rp, depth + 1)
        for s in rec.get("shards", []):
            self.shards.add(str(s))
        return rec


def audit(path: str | Path, out=sys.stdout, check_shards: bool = False) -> int:
    """Audit one output (see the module docstring). Returns the exit status."""
    path = Path(path)
    a = Audit(out, check_shards)
    prov = _prov_of(path)
    if not prov.is_file():
        print(f"audit: {path} has no provenance record ({prov} does not exist)", file=out)
        return 2
    print(f"audit of {path} (record {prov})", file=out)
    rec = a.output(path)
    git = rec.get("git", {})
    print(f"info     built at commit {git.get('commit')} (dirty: {git.get('dirty')}), rule "
          f"{rec.get('rule')}, config hash {rec.get('config_hash', '')[:12]}", file=out)
    rows = rec.get("row_shards") or {}
    for label, shards in rows.items():
        print(f"row      {label}: {len(shards)} shard(s)", file=out)
        for s in shards:
            print(f"           {s}", file=out)
    print(f"shards   the numbers come from {len(a.shards)} trace shard(s):", file=out)
    for s in sorted(a.shards):
        print(f"           {s}", file=out)
    prereg = prereg_problems(a, rec)
    for p in prereg:
        print(f"PREREG   {p}", file=out)
    if a.problems:
        print(f"audit: {len(a.problems)} problem(s): the output no longer matches its inputs; "
              f"rebuild it with snakemake {path}", file=out)
        return 1
    if prereg:
        print(f"audit: {len(prereg)} shard(s) of pre-registered collections break the pre-registration's order "
              f"(earlywarn.preregistration)", file=out)
        return 1
    print("audit: every recorded input still matches", file=out)
    return 0


def prereg_problems(a: Audit, rec: dict | None) -> list[str]:
    """:func:`earlywarn.preregistration.problems` for the shards the audit reached: the collections
    of the output's recorded config (else the working directory's config), the git repository of
    the working directory."""
    import subprocess

    from earlywarn import preregistration

    cols = ((rec or {}).get("config") or {}).get("collections")
    if cols is None:
        try:
            from earlywarn.config import load_config

            cols = load_config()["collections"]
        except Exception:          # no config to read: nothing is marked pre-registered
            cols = {}
    if not preregistration.preregistered_seeds(cols):
        return []
    manifests = {}
    for label, d in a.shard_dirs.items():
        man = d / "manifest.json"
        if man.is_file():
            manifests[label] = json.loads(man.read_text())
    top = subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True)
    repo = top.stdout.strip() if top.returncode == 0 else str(Path.cwd())
    return preregistration.problems(manifests, cols, repo)


def version() -> str:
    """``earlywarn <version> (commit <sha>[, dirty])``; the commit is unknown outside a checkout."""
    from earlywarn import __version__
    from earlywarn.provenance import git_state

    g = git_state()
    commit = g["commit"][:12] + (", dirty" if g["dirty"] else "") if g["commit"] else "unknown"
    return f"earlywarn {__version__} (commit {commit})"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="earlywarn", description="earlywarn study tools")
    ap.add_argument("--version", action="version", version=version())
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("audit", help="check a paper output's inputs against its provenance record")
    a.add_argument("output", help="e.g. paper_outputs/tab_layer_performance.tex")
    a.add_argument("--shards", action="store_true",
                   help="also check every file of each trace shard against its manifest and the trace "
                        "contract (reads activations)")
    r = sub.add_parser("runtimes", help="wall time per stage of a study run, from the rules' benchmark files")
    r.add_argument("--logs", default="logs", help="the study's logs/ (benchmark files under logs/benchmark)")
    r.add_argument("--results", default="results", help="the study's results/ (rollout shards: steps per job)")
    r.add_argument("--md", default=None, help="also write the table to this Markdown file")
    sub.add_parser("stages", help="print the stage table (earlywarn.pipeline.STAGES) as Markdown")
    s = sub.add_parser("synthetic", help="write synthetic contract-format shards for a config")
    s.add_argument("root")
    s.add_argument("--config", default=None)
    s.add_argument("--layers", default="0,1,2")
    s.add_argument("--d", type=int, default=16)
    args = ap.parse_args(argv)
    if args.cmd == "audit":
        return audit(args.output, check_shards=args.shards)
    if args.cmd == "runtimes":
        from earlywarn.runtimes import BenchmarkError, main as runtimes

        try:
            return runtimes(args.logs, args.results, args.md)
        except BenchmarkError as err:
            print(err, file=sys.stderr)
            return 1
    if args.cmd == "stages":
        from earlywarn.pipeline import markdown

        print(markdown())
        return 0
    if args.cmd == "synthetic":
        from earlywarn.traces.synthetic import main as syn

        syn([args.root] + (["--config", args.config] if args.config else [])
            + ["--layers", args.layers, "--d", str(args.d)])
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
