"""The design document is the one the code cites, and the docs' links lead somewhere.

- Every citation of the design in the repository's files (``docs/design.md §N``, also ``§N–§M`` and
  ``§N, §M``) names a section heading of docs/design.md; a citation of the design under any other name or
  path (an upper-case ``DESIGN.md``, a bare ``design.md``) is an error too.
- Every relative link of README.md and docs/*.md points to a file of the checkout (and, with a
  ``#fragment`` into a Markdown file, to one of its headings).
- The layer table of docs/design.md §9 says what tests/test_layers.py enforces.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from test_layers import ALLOWED, BASE

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "docs" / "design.md"
CITED_AS = "docs/design.md"  # the one spelling of the document, from the repository root

MENTION = re.compile(r"(?<![\w-])design\.md\b", re.IGNORECASE)
PATH_BEFORE = re.compile(r"[\w./-]*\Z")  # the directories written in front of a mention
SECTIONS = re.compile(r"\s*§\d+(?:\s*(?:–|-|,|and)\s*§\d+)*")  # "§3–§4", "§6, §11", right after it
SECTION = re.compile(r"(–|-)?\s*§(\d+)")
HEADING = re.compile(r"^## (\d+)\. ", re.MULTILINE)

FENCED = re.compile(r"^```.*?^```", re.MULTILINE | re.DOTALL)
CODE_SPAN = re.compile(r"`[^`\n]*`")
INLINE_LINK = re.compile(r"\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE_LINK = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s|$)", re.MULTILINE)
SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


def repository_files() -> list[Path]:
    """The checkout's files that git tracks or would track (not ignored), as paths under ROOT."""
    try:
        listed = subprocess.run(
            ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
            cwd=ROOT,
            capture_output=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: no list of the repository's files")
    return sorted({ROOT / name for name in listed.decode().split("\0") if name})


def text_of(path: Path) -> str | None:
    """The file's text, or None for a binary (a NUL byte, or not UTF-8) or a file that is gone."""
    try:
        data = path.read_bytes()
    except (FileNotFoundError, IsADirectoryError):
        return None
    if b"\0" in data[:8192]:
        return None
    try:
        return data.decode()
    except UnicodeDecodeError:
        return None


def design_sections(design: str) -> set[int]:
    return {int(number) for number in HEADING.findall(design)}


def cited_sections(sections: str) -> list[int]:
    """``" §5–§7, §9"`` → ``[5, 6, 7, 9]``: a range cites every section in it."""
    cited: list[int] = []
    for dash, number in SECTION.findall(sections):
        if dash and cited:
            cited += range(cited[-1] + 1, int(number))
        cited.append(int(number))
    return cited


def citation_problems(where: str, text: str, sections: set[int]) -> list[str]:
    """What is wrong with the mentions of the design in ``text`` (a file named ``where``)."""
    problems = []
    for mention in MENTION.finditer(text):
        line = text.count("\n", 0, mention.start()) + 1
        path = PATH_BEFORE.search(text, 0, mention.start())
        written = (path.group() if path else "") + mention.group()
        cited = SECTIONS.match(text, mention.end())
        if mention.group() != "design.md":
            problems.append(f"{where}:{line}: {written} is not a file of the repository; cite {CITED_AS} §N")
        elif cited and written != CITED_AS:
            problems.append(
                f"{where}:{line}: cites {written}{cited.group()}; write {CITED_AS}{cited.group()}"
            )
        elif cited:
            missing = [n for n in cited_sections(cited.group()) if n not in sections]
            if missing:
                names = ", ".join(f"§{n}" for n in missing)
                problems.append(
                    f"{where}:{line}: {CITED_AS} has no {names} (its sections: §1–§{max(sections)})"
                )
    return problems


def github_anchor(heading: str) -> str:
    """The fragment GitHub gives a heading: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def link_problems(markdown: Path) -> list[str]:
    """Relative links of a Markdown file that lead to no file, or to no heading of a Markdown file."""
    prose = CODE_SPAN.sub("", FENCED.sub("", markdown.read_text()))
    problems = []
    for target in INLINE_LINK.findall(prose) + REFERENCE_LINK.findall(prose):
        if SCHEME.match(target) or target.startswith("#"):
            continue
        path, _, fragment = target.partition("#")
        resolved = (markdown.parent / path).resolve()
        where = f"{markdown.relative_to(ROOT)}: link {target}"
        if not resolved.exists():
            problems.append(f"{where}: no such file")
        elif fragment and resolved.suffix == ".md":
            headings = re.findall(r"^#+ (.+)$", FENCED.sub("", resolved.read_text()), re.MULTILINE)
            if fragment not in {github_anchor(heading) for heading in headings}:
                problems.append(f"{where}: {path} has no heading #{fragment}")
    return problems


def test_design_sections_are_numbered_one_after_another() -> None:
    numbers = [int(number) for number in HEADING.findall(DESIGN.read_text())]
    assert numbers == list(range(1, len(numbers) + 1))


def test_every_design_citation_names_a_section_of_docs_design_md() -> None:
    sections = design_sections(DESIGN.read_text())
    problems = []
    for path in repository_files():
        # This file's own examples are wrong citations on purpose.
        text = None if path == Path(__file__).resolve() else text_of(path)
        if text is not None:
            problems += citation_problems(str(path.relative_to(ROOT)), text, sections)
    assert problems == []


def test_relative_links_of_the_docs_lead_to_files() -> None:
    documents = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    assert [problem for document in documents for problem in link_problems(document)] == []


def test_the_design_layer_table_is_the_enforced_one() -> None:
    """Each row of §9's table: `part` | what it is | the parts it may import (besides the base modules)."""
    design = DESIGN.read_text()
    layers = design[design.index("\n## 9. ") : design.index("\n## 10. ")]
    documented = {}
    for part, imports in re.findall(r"^\| `(\w+)` \|[^|\n]*\|([^|\n]*)\|$", layers, re.MULTILINE):
        documented[part] = set(re.findall(r"`(\w+)`", imports)) if "everything" not in imports else {"*"}
    enforced = {part: allowed - BASE for part, allowed in ALLOWED.items() if part not in BASE}
    assert documented == enforced | {"cli": {"*"}}


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("as docs/design.md §4 says", []),
        ("(docs/design.md §3–§4, docs/wire-format.md §11)", []),
        ("(docs/design.md §6, §11)", []),
        ("see docs/design.md and its layers", []),
        ("see docs/design.md §99", ["docs/design.md has no §99"]),
        ("(docs/design.md §11–§13)", ["docs/design.md has no §13"]),
        ("(docs/design.md §3, §13 and §14)", ["docs/design.md has no §13, §14 (its sections: §1–§12)"]),
        ("the layers of DESIGN.md §9", ["DESIGN.md is not a file of the repository"]),
        ("from ../shared/DESIGN.md", ["../shared/DESIGN.md is not a file"]),
        ("the layers of design.md §3", ["cites design.md §3; write docs/design.md §3"]),
        ("python/docs/design.md §3", ["cites python/docs/design.md §3"]),
        ("rsdfm_design.md §3 and design.mdx", []),
    ],
)
def test_the_citation_check_catches_a_dangling_or_misspelt_citation(text: str, expected: list[str]) -> None:
    problems = citation_problems("x.py", f"first line\n{text}\n", set(range(1, 13)))
    assert len(problems) == len(expected)
    for problem, part in zip(problems, expected, strict=True):
        assert problem.startswith("x.py:2: ") and part in problem


def test_the_link_check_catches_a_missing_file_or_heading(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "spec.md").write_text("# Spec\n\n## 11. Signed envelope (`rsdfm-signed/1`)\n")
    readme = tmp_path / "README.md"
    readme.write_text(
        "[spec](docs/spec.md), [envelope](docs/spec.md#11-signed-envelope-rsdfm-signed1), [web](https://x.org),\n"
        "[here](#top), `[code](not/a/file.md)`, [gone](docs/gone.md), [bad](docs/spec.md#12-missing)\n"
        "```\n[fenced](nor/this.md)\n```\n[ref]: docs/also-gone.png\n"
    )
    assert link_problems(readme) == [
        "README.md: link docs/gone.md: no such file",
        "README.md: link docs/spec.md#12-missing: docs/spec.md has no heading #12-missing",
        "README.md: link docs/also-gone.png: no such file",
    ]
