"""The docs stand alone: links resolve inside the repository, cited sections exist, no machine paths.

Checked on README.md, BENCHMARKS.md and docs/*.md:

- every relative link ``[text](target)`` and image ``![alt](target)`` names a file or folder of
  the repository, and a ``#fragment`` names a heading of the target (GitHub's slug rules);
- every ``methods.md §X`` label cited in a ``*.py`` or ``*.md`` file is a heading label of
  docs/methods.md, and every ``X.md, "Title"`` citation names a heading of X.md;
- no doc contains an absolute path of one machine (``/work/``, ``/home/``, ...);
- nothing points at briefing files that are not in the repository.

The checkers return lists of problems, so the negative tests below can show they catch a break.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
METHODS = DOCS / "methods.md"

# folders that are not the project's sources (virtual environments, builds, caches, results)
_SKIP_DIRS = {"build", "dist", "node_modules", "__pycache__"}


def doc_files(root: Path = ROOT) -> list[Path]:
    """The pages a reader follows: README.md, BENCHMARKS.md and docs/*.md."""
    files = [root / "README.md", root / "BENCHMARKS.md", *sorted((root / "docs").glob("*.md"))]
    return [f for f in files if f.is_file()]


def source_files(root: Path = ROOT, suffixes=(".py", ".md")) -> list[Path]:
    """Every ``*.py`` and ``*.md`` file of the repository (no hidden, build or venv folders)."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [
            d
            for d in dirnames
            if not d.startswith(".") and d not in _SKIP_DIRS and not d.endswith(".egg-info")
        ]
        out += [Path(dirpath) / f for f in filenames if f.endswith(suffixes)]
    # this file's negative tests cite missing sections on purpose
    return sorted(f for f in out if f.resolve() != Path(__file__).resolve())


# ---- markdown parsing ---------------------------------------------------------------------

_FENCE = re.compile(r"^(```|~~~)")
_CODE_SPAN = re.compile(r"(`+)(.+?)\1")
_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")


def prose_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) outside fenced code blocks, with code spans blanked out."""
    out, fenced = [], False
    for no, line in enumerate(text.splitlines(), 1):
        if _FENCE.match(line.lstrip()):
            fenced = not fenced
            continue
        if not fenced:
            out.append((no, _CODE_SPAN.sub(lambda m: " " * len(m.group(0)), line)))
    return out


def headings(text: str) -> list[str]:
    """Heading texts (ATX headings outside code blocks), inline markup reduced to its text."""
    out, fenced = [], False
    for line in text.splitlines():
        if _FENCE.match(line.lstrip()):
            fenced = not fenced
            continue
        m = None if fenced else _HEADING.match(line)
        if m:
            t = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", m.group(2))  # links -> their text
            out.append(t.replace("`", "").replace("*", ""))
    return out


def github_slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens.

    >>> github_slug("a4. Truncated FIR kernels (what the code uses)")
    'a4-truncated-fir-kernels-what-the-code-uses'
    >>> github_slug("Labels (open_labels)")
    'labels-open_labels'
    """
    s = heading.strip().lower()
    s = re.sub(r"[^\w\- ]", "", s)  # \w is Unicode-aware, as GitHub's filter is
    return s.replace(" ", "-")


def anchors(text: str) -> set[str]:
    """Every anchor GitHub generates for a page (repeated headings get -1, -2, ...)."""
    seen: dict[str, int] = {}
    out = set()
    for h in headings(text):
        slug = github_slug(h)
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


# ---- checkers -----------------------------------------------------------------------------


def broken_links(files, root: Path = ROOT) -> list[str]:
    """Relative links and #fragments that do not resolve inside ``root``."""
    problems = []
    root = root.resolve()
    for f in files:
        for no, line in prose_lines(f.read_text(encoding="utf-8")):
            for target in _LINK.findall(line):
                if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # http:, mailto:, data:
                    continue
                path_part, _, fragment = target.partition("#")
                where = f"{f.relative_to(root)}:{no}: {target}"
                dest = f if not path_part else (f.parent / path_part).resolve()
                if path_part.startswith("/"):
                    problems.append(f"{where}: absolute link")
                    continue
                if not dest.exists():
                    problems.append(f"{where}: no such file")
                    continue
                if root not in dest.parents and dest != root:
                    problems.append(f"{where}: points outside the repository")
                    continue
                if fragment and dest.suffix == ".md":
                    if fragment not in anchors(dest.read_text(encoding="utf-8")):
                        problems.append(f"{where}: no heading with anchor #{fragment}")
    return problems


def methods_labels(methods: Path = METHODS) -> set[str]:
    """Labels of docs/methods.md's headings: 'a4' for '### a4. Truncated ...', 'b' for '## b. ...'."""
    out = set()
    for h in headings(methods.read_text(encoding="utf-8")):
        m = re.match(r"([a-e]\d*)\.\s", h)
        if m:
            out.add(m.group(1))
    return out


_LABEL = r"[a-e]\d*(?!\w)"
_LABEL_LIST = rf"{_LABEL}(?:\s*[-–]\s*{_LABEL})?(?:\s*,\s*{_LABEL}(?:\s*[-–]\s*{_LABEL})?)*"
# "docs/methods.md §a4", "[methods.md](methods.md) §e1–e6, e9", "methods.md §e5, e6, e9"
_CITE = re.compile(rf"methods\.md\)?,?\s*§\s*({_LABEL_LIST})")
_SELF_CITE = re.compile(rf"§({_LABEL})")  # inside methods.md: "(§a4)"
# 'docs/phantom.md, "Sources"', '[kernel.md](kernel.md), "eps"'
_TITLE_CITE = re.compile(r"([\w./-]+\.md)\)?,\s*\"([^\"]+)\"")


def expand_labels(text: str) -> list[str]:
    """'e1–e6, e9' -> ['e1', ..., 'e6', 'e9']; 'a4' -> ['a4']."""
    out = []
    for part in re.split(r"\s*,\s*", text.strip()):
        m = re.fullmatch(r"([a-e])(\d+)\s*[-–]\s*([a-e])?(\d+)", part)
        if m and (m.group(3) in (None, m.group(1))):
            out += [f"{m.group(1)}{k}" for k in range(int(m.group(2)), int(m.group(4)) + 1)]
        else:
            out += [p.strip() for p in re.split(r"[-–]", part)]
    return out


def missing_labels(files, methods: Path = METHODS, root: Path = ROOT) -> list[str]:
    """``methods.md §X`` citations whose label is not a heading of methods.md."""
    have = methods_labels(methods)
    problems = []
    for f in files:
        text = f.read_text(encoding="utf-8")
        pattern = _SELF_CITE if f.resolve() == methods.resolve() else _CITE
        for no, line in enumerate(text.splitlines(), 1):
            for m in pattern.finditer(line):
                for label in expand_labels(m.group(1)):
                    if label not in have:
                        problems.append(f"{f.relative_to(root)}:{no}: methods.md §{label} does not exist")
    return problems


def missing_titles(files, root: Path = ROOT) -> list[str]:
    """``X.md, "Title"`` citations whose page has no heading starting with Title."""
    problems = []
    for f in files:
        for no, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1):
            for page, title in _TITLE_CITE.findall(line):
                candidates = [root / page, f.parent / page, root / "docs" / page]
                dest = next((c for c in candidates if c.is_file()), None)
                where = f"{f.relative_to(root)}:{no}: {page}, {title!r}"
                if dest is None:
                    problems.append(f"{where}: no such page")
                elif not any(h.startswith(title) for h in headings(dest.read_text(encoding="utf-8"))):
                    problems.append(f"{where}: no such heading")
    return problems


_MACHINE_PATH = re.compile(r"(?<![\w.~-])/(?:work|root|home|tmp|Users|mnt)/")


def machine_paths(files, root: Path = ROOT) -> list[str]:
    """Absolute paths of one machine in the docs (a reader elsewhere cannot follow them)."""
    problems = []
    for f in files:
        for no, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1):
            if _MACHINE_PATH.search(line):
                problems.append(f"{f.relative_to(root)}:{no}: {line.strip()}")
    return problems


# names of briefing files that never were in the repository (split so this file does not match)
_OUTSIDE = tuple(name + ".md" for name in ("METHODS", "DESIGN", "PHANTOM"))


def outside_references(files, root: Path = ROOT) -> list[str]:
    problems = []
    for f in files:
        for no, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1):
            if any(name in line for name in _OUTSIDE):
                problems.append(f"{f.relative_to(root)}:{no}: {line.strip()}")
    return problems


# ---- the repository's own docs ------------------------------------------------------------


def test_there_are_docs_to_check():
    names = {f.name for f in doc_files()}
    assert {"README.md", "BENCHMARKS.md", "methods.md", "phantom.md"} <= names


def test_relative_links_resolve():
    assert broken_links(doc_files()) == []


def test_cited_methods_labels_exist():
    labels = methods_labels()
    # the labels the code is written against
    expected = {f"a{k}" for k in range(1, 7)} | {"b", "c1", "c2", "c3", "c4", "d"}
    assert expected | {f"e{k}" for k in range(1, 12)} <= labels
    assert missing_labels(source_files()) == []


def test_cited_section_titles_exist():
    assert missing_titles(source_files()) == []


def test_no_machine_paths_in_docs():
    assert machine_paths(doc_files()) == []


def test_no_references_to_files_outside_the_repository():
    assert outside_references(source_files()) == []


# ---- the checkers catch what they should --------------------------------------------------


@pytest.fixture
def tiny_repo(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "methods.md").write_text(
        "# Methods\n\n## a. Filters\n\n### a1. Kernels\n\nSee §a1 and §a9.\n\n## e. Checks\n\n### e1. One\n"
    )
    (tmp_path / "docs" / "page.md").write_text(
        "# Page\n\n## Sources\n\n"
        "[ok](methods.md#a1-kernels) [ok too](../README.md) [web](https://example.org/x)\n"
        "```\n[inside a code block](missing.md)\n```\n"
        "`[in a code span](missing.md)`\n"
    )
    (tmp_path / "README.md").write_text("# R\n\n[page](docs/page.md#sources)\n")
    return tmp_path


def test_checkers_accept_a_clean_tree(tiny_repo):
    files = doc_files(tiny_repo)
    assert broken_links(files, tiny_repo) == []
    assert machine_paths(files, tiny_repo) == []
    assert methods_labels(tiny_repo / "docs" / "methods.md") == {"a", "a1", "e", "e1"}


def test_broken_link_anchor_and_outside_link_are_caught(tiny_repo):
    page = tiny_repo / "docs" / "page.md"
    page.write_text(
        page.read_text()
        + "[gone](moved.md) ![img](figures/none.png) [bad anchor](methods.md#a2-nothing)"
        + " [outside](../../elsewhere.md) [abs](/etc/passwd)\n"
    )
    problems = broken_links(doc_files(tiny_repo), tiny_repo)
    assert len(problems) == 5, problems
    assert any("moved.md: no such file" in p for p in problems)
    assert any("#a2-nothing" in p for p in problems)
    assert any("absolute link" in p for p in problems)


def test_missing_labels_and_titles_are_caught(tiny_repo):
    code = tiny_repo / "mod.py"
    code.write_text(
        '"""See docs/methods.md §a1, docs/methods.md §e1-e3 and docs/page.md, "Sources"."""\n'
        '# docs/page.md, "Nowhere"\n'
    )
    methods = tiny_repo / "docs" / "methods.md"
    problems = missing_labels([code, methods], methods, tiny_repo)
    assert sorted(p.split(": ")[-1] for p in problems) == [
        "methods.md §a9 does not exist",
        "methods.md §e2 does not exist",
        "methods.md §e3 does not exist",
    ]
    titles = missing_titles([code], tiny_repo)
    assert len(titles) == 1 and "Nowhere" in titles[0]


def test_machine_paths_and_outside_references_are_caught(tiny_repo):
    page = tiny_repo / "docs" / "page.md"
    page.write_text(page.read_text() + "run /work/venv/bin/python x.py, or see " + _OUTSIDE[0] + "\n")
    assert len(machine_paths(doc_files(tiny_repo), tiny_repo)) == 1
    assert len(outside_references([page], tiny_repo)) == 1
    # relative paths and URLs with such segments are not machine paths
    page.write_text("docs/work/x and https://example.org/home/y and ./tmp/z\n")
    assert machine_paths([page], tiny_repo) == []


def test_github_slugs():
    assert github_slug("Labels (`open_labels`)".replace("`", "")) == "labels-open_labels"
    assert github_slug("What is in a dataset (and the published facts behind it)") == (
        "what-is-in-a-dataset-and-the-published-facts-behind-it"
    )
    assert github_slug("Seam-free chunked marching cubes: the argument") == (
        "seam-free-chunked-marching-cubes-the-argument"
    )
    assert anchors("# A\n## A\n## A\n") == {"a", "a-1", "a-2"}
