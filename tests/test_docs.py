"""The documents hold together: the design document is the one the code cites (every
"docs/<file>.md §N" resolves to a section of that file), and every relative Markdown link in
README.md and docs/ names a file that exists (and a heading of it, for a `#anchor`)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "docs" / "design.md"
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
SECTION_REF = re.compile(r"docs/([\w./-]+?\.md) §(\d+(?:\.\d+)*)")
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def _repo_files(suffixes: tuple[str, ...] = (".py", ".md", ".toml")) -> list[Path]:
    files = [ROOT / "README.md", ROOT / "Makefile", *ROOT.glob("*.toml")]
    files += [p for p in ROOT.glob("*/**/*") if p.suffix in suffixes and p.is_file()
              and not {".venv", ".git", "runs"} & set(p.relative_to(ROOT).parts)]
    return files


def _without_code(text: str) -> str:
    """The text outside fenced code blocks and inline code spans (links there are not links)."""
    text = re.sub(r"^(```|~~~).*?^\1[^\n]*$", "", text, flags=re.M | re.S)
    return re.sub(r"`[^`\n]*`", "", text)


def _sections(path: Path) -> set[str]:
    """Section numbers of a document's headings: `## 8. Title`, `### 5.5 Title`, `## §8 Title`."""
    text = re.sub(r"^```.*?^```", "", path.read_text(encoding="utf-8"), flags=re.M | re.S)
    return set(re.findall(r"^#{1,6} §?(\d+(?:\.\d+)*)\.?(?:\s|$)", text, flags=re.M))


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip()).lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", path.read_text(encoding="utf-8"), flags=re.M | re.S)
    seen: dict[str, int] = {}
    out = set()
    for heading in re.findall(r"^#{1,6} (.+?)\s*#*\s*$", text, flags=re.M):
        slug = _slug(heading)
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def broken_links(path: Path, text: str) -> list[str]:
    """Relative links in `text` (a Markdown file at `path`) that name no file or no heading."""
    bad = []
    for target in LINK.findall(_without_code(text)):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, flags=re.I):        # https:, mailto:, …
            continue
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        if not dest.exists():
            bad.append(f"{target} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{target} (no heading #{anchor})")
    return bad


def test_every_relative_link_in_the_documents_resolves():
    links = {str(p.relative_to(ROOT)): broken_links(p, p.read_text(encoding="utf-8")) for p in DOCS}
    assert {f: b for f, b in links.items() if b} == {}
    assert sum(len(LINK.findall(_without_code(p.read_text(encoding="utf-8")))) for p in DOCS) > 20


def test_the_link_check_sees_a_broken_link():
    page = ROOT / "docs" / "guide" / "flying.md"
    assert broken_links(page, "[ok](../design.md) [ok](telemetry.md#two-hosts) `[code](nowhere.md)`") == []
    assert broken_links(page, "see [this](no-such-page.md)") == ["no-such-page.md (no such file)"]
    assert broken_links(page, "see [this](telemetry.md#no-such-heading)") == [
        "telemetry.md#no-such-heading (no heading #no-such-heading)"]


def test_every_design_reference_in_the_code_resolves():
    sections = _sections(DESIGN)
    assert {"1", "3", "5", "5.5", "5.6", "10", "11"} <= sections
    cited: dict[str, set[str]] = {}
    for path in _repo_files():
        if path == DESIGN:
            continue
        for ref in re.findall(r"docs/design\.md §(\d+(?:\.\d+)?)", path.read_text(encoding="utf-8")):
            cited.setdefault(ref, set()).add(str(path.relative_to(ROOT)))
    assert len(cited) > 5                                   # the code does cite it
    assert {ref: files for ref, files in cited.items() if ref not in sections} == {}


def test_every_section_reference_names_a_document_and_a_section_in_it():
    bad: dict[str, str] = {}
    refs = 0
    for path in _repo_files():
        for doc, section in SECTION_REF.findall(path.read_text(encoding="utf-8")):
            refs += 1
            target = ROOT / "docs" / doc
            where = f"{path.relative_to(ROOT)}: docs/{doc} §{section}"
            if not target.exists():
                bad[where] = "no such document"
            elif section not in _sections(target):
                bad[where] = "no such section"
    assert refs > 50
    assert bad == {}


def test_no_reference_to_a_document_outside_the_repository():
    files = [ROOT / "README.md", *ROOT.glob("*/**/*.py"), *ROOT.glob("*/**/*.toml")]
    stale = [str(p.relative_to(ROOT)) for p in files
             if ".venv" not in p.parts and re.search(r"DESIGN(\.md)? §", p.read_text(encoding="utf-8"))]
    assert stale == []
