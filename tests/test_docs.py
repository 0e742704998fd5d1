"""The documentation stands on its own: README.md is a short front door, every link and every file reference
in the docs and in the code's docstrings and comments points to a file of this repository, and the Quick start
commands are the ones CI runs."""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").rglob("*.md"))
MARKDOWN = [README, *DOCS]
CODE_DIRS = ("stamp_deploy", "cli", "examples", "tests")

QUICK_START = (
    "python3 -m venv .venv && .venv/bin/pip install torch==2.13.0 '.[train,serve]' && .venv/bin/stamp demo",
    "python3 -m venv .venv && .venv/bin/pip install torch==2.13.0 '.[test]' && .venv/bin/python -m pytest -q",
)

_FENCE = re.compile(r"^\s*(```|~~~)")
_LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
_MD_REF = re.compile(r"(?<![\w/.-])((?:[\w.-]+/)*[\w-][\w.-]*\.md)(?![\w-])")
_DOCS_REF = re.compile(r"(?<![\w/.-])(docs/[\w./-]*[\w/])")
_REPO_PATH = re.compile(r"`((?:stamp_deploy|cli|examples|tests|docs|zoo|\.ci)/[^`\s]*)`")


def _prose_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of the lines outside fenced code blocks."""
    out, fenced = [], False
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if _FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            out.append((n, line))
    return out


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]|<[^>]*>", "", heading).strip().lower()
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    anchors = set()
    for _, line in _prose_lines(path):
        m = _HEADING.match(line)
        if m:
            slug = _slug(m.group(2))
            k = seen.get(slug, 0)
            anchors.add(slug if k == 0 else f"{slug}-{k}")
            seen[slug] = k + 1
    return anchors


def _links(path: Path):
    for n, line in _prose_lines(path):
        for m in _LINK.finditer(re.sub(r"`[^`]*`", "", line)):
            yield n, m.group(1)


def test_readme_is_a_short_front_door():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines; at most 250 (move detail into docs/)"


def test_quick_start_commands_are_present_and_first():
    lines = README.read_text(encoding="utf-8").splitlines()
    for command in QUICK_START:
        assert command in lines, f"README.md lacks the Quick start command {command!r} on a line of its own"
    first_pytest = next(line for line in lines if "pytest" in line)
    assert first_pytest == QUICK_START[1], (
        f"the first README line with 'pytest' is what .ci/run runs, got {first_pytest!r}"
    )
    assert lines.index(QUICK_START[0]) < lines.index(QUICK_START[1])


@pytest.mark.parametrize("path", MARKDOWN, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_point_to_files_that_exist(path):
    broken = []
    for n, target in _links(path):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        file, _, anchor = target.partition("#")
        dest = (path.parent / file).resolve() if file else path
        where = f"{path.relative_to(ROOT)}:{n}: {target}"
        if not dest.exists():
            broken.append(f"{where}: no such file")
        elif ROOT not in dest.parents and dest != ROOT:
            broken.append(f"{where}: outside the repository")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(f"{where}: no heading with anchor #{anchor} in {dest.relative_to(ROOT)}")
    assert not broken, "broken links:\n" + "\n".join(broken)


def _skip_placeholder(path: str) -> bool:
    """Paths with a placeholder segment (zoo/NAME.json, exports/packs/GROUP--AGENT) or a glob are examples."""
    return "*" in path or any(re.search(r"[A-Z]{3,}", seg) and not seg.endswith(".md") for seg in path.split("/"))


@pytest.mark.parametrize("path", MARKDOWN, ids=lambda p: str(p.relative_to(ROOT)))
def test_repository_paths_named_in_the_docs_exist(path):
    missing = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        for ref in _REPO_PATH.findall(line):
            ref = ref.rstrip(".,;:")
            if not _skip_placeholder(ref) and not (ROOT / ref).exists():
                missing.append(f"{path.relative_to(ROOT)}:{n}: {ref}")
    assert not missing, "paths that are not in the repository:\n" + "\n".join(missing)


def _docstrings_and_comments(path: Path):
    """(line number, text) of every docstring (module, class, function) and comment of a Python file."""
    source = path.read_text(encoding="utf-8")
    for node in ast.walk(ast.parse(source, str(path))):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if (
                body
                and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)
            ):
                yield body[0].lineno, body[0].value.value
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            yield tok.start[0], tok.string


def _references(text: str) -> set[str]:
    refs = {m.rstrip(".") for m in _MD_REF.findall(text)}
    refs |= {m.rstrip(".") for m in _DOCS_REF.findall(text)}
    return refs


PY_FILES = sorted(p for d in CODE_DIRS for p in (ROOT / d).rglob("*.py") if "__pycache__" not in p.parts)


def test_code_references_to_docs_point_to_files_that_exist():
    assert PY_FILES, "no Python files found"
    missing = []
    for path in PY_FILES:
        for line, text in _docstrings_and_comments(path):
            for ref in sorted(_references(text)):
                if not ((ROOT / ref).exists() or (path.parent / ref).exists()):
                    missing.append(f"{path.relative_to(ROOT)}:{line}: {ref}")
    assert not missing, "docstrings and comments citing files that are not in the repository:\n" + "\n".join(missing)


def test_reference_scanner_catches_a_missing_file(tmp_path):
    """The scanner itself: a docstring citing a file outside the repository is found."""
    module = tmp_path / "m.py"
    module.write_text(
        '"""The contract (DESIGN.md section 4), see docs/design.md."""\n# and docs/nowhere.md, too\nx = "t.md"\n'
    )
    refs = {ref for _, text in _docstrings_and_comments(module) for ref in _references(text)}
    assert refs == {"DESIGN.md", "docs/design.md", "docs/nowhere.md"}
    assert not (ROOT / "DESIGN.md").exists() and (ROOT / "docs" / "design.md").exists()


def _packages() -> list[str]:
    pkg = ROOT / "stamp_deploy"
    names = [p.stem for p in pkg.glob("*.py") if p.stem != "__init__"]
    names += [p.name for p in pkg.iterdir() if p.is_dir() and (p / "__init__.py").exists()]
    return sorted(names)


def test_readme_and_design_name_every_package():
    readme = README.read_text(encoding="utf-8")
    design = (ROOT / "docs" / "design.md").read_text(encoding="utf-8")
    packages = _packages()
    assert len(packages) >= 12
    assert not [p for p in packages if f"stamp_deploy.{p}" not in readme], (
        "packages missing from README.md's stage table"
    )
    rows = set(re.findall(r"^\| `(\w+)` \|", design, re.M))
    assert not [p for p in packages if p not in rows], "packages missing from docs/design.md, section Packages"
