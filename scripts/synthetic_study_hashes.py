"""Build the synthetic study of the tests (real Snakemake, synthetic contract-format shards; see
tests/offline_fixtures.built_study) and print the sha256 of every paper output (sidecars left out,
they hold times). Run before and after a change that must not change any number:

    .venv/bin/python scripts/synthetic_study_hashes.py [COPY_DIR]

With COPY_DIR the outputs are copied there too (to diff them)."""
import hashlib
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from offline_fixtures import _BUILT, built_study  # noqa: E402

work = built_study()
dest = Path(sys.argv[1]) if len(sys.argv) > 1 else None
if dest:
    dest.mkdir(parents=True, exist_ok=True)
for p in sorted((work / "paper_outputs").iterdir()):
    if p.name.endswith(".prov.json"):
        continue
    print(hashlib.sha256(p.read_bytes()).hexdigest(), p.name)
    if dest:
        shutil.copy2(p, dest / p.name)
print(f"# built in {_BUILT['build_s']:.0f} s", file=sys.stderr)
