"""Every relative link in the README and in docs/ resolves to a file of the checkout (a reader
who follows one never lands on nothing), and the README stays short."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)#\s]+)(#[^)]*)?\)")


def _docs():
    return [ROOT / "README.md", ROOT / "paper_outputs" / "README.md"] + sorted((ROOT / "docs").glob("*.md"))


def test_every_relative_link_resolves():
    bad, n = [], 0
    for doc in _docs():
        for target, _ in LINK.findall(doc.read_text()):
            if re.match(r"[a-z]+:", target):          # http:, https:, mailto:
                continue
            n += 1
            if not (doc.parent / target).exists():
                bad.append(f"{doc.relative_to(ROOT)}: {target}")
    assert not bad, bad
    assert n >= 20, n
    print(f"\n{n} relative links resolve")


def test_the_readme_is_short_and_names_no_file_a_user_lacks():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 120
    assert "PROTOCOL.md" not in text and not re.search(r"\bissue \d+", text) and not re.search(r"\bflaw \d+", text)
