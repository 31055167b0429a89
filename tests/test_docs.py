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


DOCS = ROOT / "docs"
ISSUE = re.compile(r"\bissues? #?\d+", re.IGNORECASE)     # "issue 13", "issues 32 and 44", "Issue #7"
FLAW = re.compile(r"\bflaws? \d+", re.IGNORECASE)
ANCHOR_LINK = re.compile(r"\]\(([^)#\s]*)#([^)\s]+)\)")


def _slugs(path: Path) -> set:
    """The anchors GitHub makes of a Markdown file's headings (lower case, punctuation dropped,
    spaces to hyphens, a repeated heading numbered -1, -2, ...)."""
    seen, out, fenced = {}, set(), False
    for line in path.read_text().splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
        m = None if fenced else re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            slug = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
            n = seen.get(slug, 0)
            seen[slug] = n + 1
            out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def test_users_docs_name_no_issue_numbers():
    """The docs describe the code, not the tracker: a user cannot follow "issue 13's item 3"."""
    bad = [f"{d.relative_to(ROOT)}:{i}: {line.strip()[:80]}"
           for d in sorted(DOCS.glob("*.md")) for i, line in enumerate(d.read_text().splitlines(), 1)
           if ISSUE.search(line)]
    assert not bad, bad


def test_flaw_numbers_point_at_the_protocols_list():
    """"flaw N" means the original code's numbered flaw in docs/protocol.md: every other doc that
    uses it links protocol.md."""
    users = [d for d in sorted(DOCS.glob("*.md")) if d.name != "protocol.md" and FLAW.search(d.read_text())]
    bad = [d.name for d in users if not re.search(r"\]\((\./)?protocol\.md[#)]", d.read_text())]
    assert not bad, f"these docs say 'flaw N' without linking protocol.md: {bad}"


def test_every_anchor_names_a_heading():
    bad, n = [], 0
    for doc in _docs():
        for target, anchor in ANCHOR_LINK.findall(doc.read_text()):
            if re.match(r"[a-z]+:", target) or not (target == "" or target.endswith(".md")):
                continue
            n += 1
            dest = doc if target == "" else doc.parent / target
            if not dest.exists() or anchor not in _slugs(dest):
                bad.append(f"{doc.relative_to(ROOT)}: {target}#{anchor}")
    assert not bad, bad
    assert n >= 1, n
