"""Citations in docstrings and comments resolve inside the repository.

Code cites the account of the PyTorch originals as ``docs/reference.md, B.4`` (also ``A.2-A.5``,
``C.1/C.4``, ``E.1 / E.2``, ``B.1, B.2``, ``D``); every cited section must be a heading of
docs/reference.md. Documents that are not in the repository (a bare "reference B.4", "DESIGN.md")
must not be cited. Relative links in the Markdown files must point at files that exist.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "docs" / "reference.md"
SOURCE_DIRS = ("mambaplace_jax", "configs", "tests", "benchmarks")
SOURCE_FILES = ("train.py",)
MARKDOWN = ("README.md", "RESULTS.md", "BENCHMARKS.md")

SECTION = r"[A-H](?:\.\d+)?"
# "docs/reference.md, B.2 / B.4 / B.5", "docs/reference.md, A.2-A.5", "docs/reference.md, C.1 and C.4"
CITATION = re.compile(
    rf"docs/reference\.md,\s+({SECTION}(?:\s*(?:/|-|,|and)\s*{SECTION})*)(?!\w|\.\d)")
# A section number anywhere in code text, e.g. "(B.1)" after an earlier full citation.
SECTION_TOKEN = re.compile(r"(?<![\w.])([A-H]\.\d+)(?!\w|\.\d)")
BARE_REFERENCE = re.compile(r"\breference [A-H](?:\.\d|\b)")


def _sources() -> list[Path]:
    """The checked files; this one is left out (its examples are bad citations on purpose)."""
    files = [ROOT / f for f in SOURCE_FILES if (ROOT / f).exists()]
    for d in SOURCE_DIRS:
        files += sorted(p for p in (ROOT / d).rglob("*.py") if ".venv" not in p.parts)
    return [f for f in files if f.resolve() != Path(__file__).resolve()]


def _text(path: Path) -> str:
    """The file with line breaks, indentation and comment markers folded into single spaces."""
    return re.sub(r"\s*\n\s*(?:#\s*)?", " ", path.read_text(encoding="utf-8"))


def _headings(markdown: str) -> list[str]:
    return [m.group(1).strip() for m in re.finditer(r"^#{1,6}\s+(.+)$", markdown, re.M)]


def reference_sections() -> set[str]:
    """Section ids of docs/reference.md: the "B" of "## B. Models", the "B.4" of "### B.4 ..."."""
    ids = set()
    for heading in _headings(REFERENCE.read_text(encoding="utf-8")):
        m = re.match(rf"({SECTION})[.\s]", heading + " ")
        if m:
            ids.add(m.group(1))
    return ids


def check_citations(files, sections, root: Path = ROOT) -> list[str]:
    """Every problem found, as "path: what"; empty when every citation resolves."""
    problems = []
    for path in files:
        text = _text(path)
        rel = path.relative_to(root)
        for m in CITATION.finditer(text):
            for sec in re.findall(SECTION, m.group(1)):
                if sec not in sections:
                    problems.append(f"{rel}: cites docs/reference.md, {sec}: no such heading")
        tokens = SECTION_TOKEN.findall(text)
        for sec in tokens:
            if sec not in sections:
                problems.append(f"{rel}: section {sec} is not a heading of docs/reference.md")
        if tokens and "docs/reference.md" not in text:
            problems.append(f"{rel}: cites sections {sorted(set(tokens))} without naming "
                            "docs/reference.md")
        for m in BARE_REFERENCE.finditer(text):
            problems.append(f"{rel}: bare citation {m.group(0)!r} (cite docs/reference.md, X.Y)")
        if "DESIGN.md" in text:
            problems.append(f"{rel}: cites DESIGN.md, which is not in the repository")
    return problems


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading."""
    s = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return s.replace(" ", "-")


def check_links(md_files, root: Path = ROOT) -> list[str]:
    problems = []
    for md in md_files:
        text = md.read_text(encoding="utf-8")
        anchors = {_slug(h) for h in _headings(text)}
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
                continue
            path, _, anchor = target.partition("#")
            rel = md.relative_to(root)
            if not path:
                if anchor not in anchors:
                    problems.append(f"{rel}: link #{anchor}: no such heading")
            elif not (md.parent / path).exists():
                problems.append(f"{rel}: link {target}: no such file")
    return problems


def test_reference_has_sections():
    sections = reference_sections()
    for sec in ("A", "A.1", "A.6", "B", "B.1", "B.7", "C.1", "C.4", "D", "E.1", "E.3"):
        assert sec in sections, sec


def test_citations_resolve():
    files = _sources()
    assert len(files) > 20
    assert check_citations(files, reference_sections()) == []


def test_citations_are_found():
    # The code does cite the reference, and the checker does see the citations.
    text = " ".join(_text(p) for p in _sources())
    assert len(CITATION.findall(text)) >= 30


@pytest.mark.parametrize("line, bad", [
    ("see docs/reference.md, B.9", True),
    ("see docs/reference.md, A.2-A.9", True),
    ("follows reference B.4", True),
    ("as in reference D)", True),
    ("see DESIGN.md", True),
    ("(B.9) without docs/reference.md", True),
    ("(docs/reference.md, B.4), then (B.1)", False),
    ("ends the sentence: docs/reference.md, B.9.", True),
    ("docs/reference.md, B.3 ii and D.", False),
    ("the reference data, docs/reference.md, D", False),
])
def test_checker_flags(tmp_path, line, bad):
    f = tmp_path / "m.py"
    f.write_text(f'"""{line}"""\n# and a comment\n')
    assert bool(check_citations([f], reference_sections(), root=tmp_path)) == bad


def test_markdown_links_exist():
    md_files = [ROOT / f for f in MARKDOWN if (ROOT / f).exists()]
    md_files += sorted((ROOT / "docs").glob("*.md"))
    assert check_links(md_files) == []


def test_link_checker_flags(tmp_path):
    (tmp_path / "there.md").write_text("# Here\n")
    md = tmp_path / "doc.md"
    md.write_text("# A heading\n[ok](there.md) [ok](#a-heading) [ok](https://x.org/y)\n"
                  "[bad](missing.md) [bad](#no-heading)\n")
    assert len(check_links([md], root=tmp_path)) == 2
