"""The docs a user reads: a short README, short paragraphs, links that resolve, commands that exist.

Cheap checks, no robosuite: the pages are read as text, the modules they name are looked up by
importlib's path finder without importing them, and the demo maker runs ``--help``.
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from importlib.machinery import ModuleSpec, PathFinder
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README_MAX_LINES = 200
PARAGRAPH_MAX_CHARS = 1200

#: Markdown files a user reads: the README and every page under docs/.
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
#: Superseded results keep their own words; their folders are exempt from the paragraph rule.
CURRENT_PAGES = [page for page in PAGES if "archive" not in page.relative_to(ROOT).parts]

_FENCE = re.compile(r"^\s*(```|~~~)")
_LIST_ITEM = re.compile(r"^\s*([-*+]|\d+\.)\s")
_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
_INLINE_CODE = re.compile(r"`([^`\n]+)`")
_MODULE = re.compile(r"(?:^|[\s;&|(])(?:\S*/)?python3?\s+(?:-[A-Za-z]+\s+)*-m\s+([A-Za-z_][\w.]*)")
_SCRIPT = re.compile(r"(?:^|[\s;&|(])(?:\S*/)?python3?\s+((?:benchmarks|docs|scripts|tests)/[\w./-]+\.py)\b")
_CONSOLE = re.compile(r"(?:^|[\s;&|(/])(dgql-[a-z-]+)\b")


def _rel(page: Path) -> str:
    return str(page.relative_to(ROOT))


def _split(page: Path) -> tuple[list[str], list[str]]:
    """The page's prose paragraphs (a list item starts its own) and the text of its fenced code blocks."""
    paragraphs: list[str] = []
    code: list[str] = []
    current: list[str] = []
    in_fence = False

    def close() -> None:
        if current:
            paragraphs.append(" ".join(current))
            current.clear()

    for line in page.read_text(encoding="utf-8").splitlines():
        stripped = line.strip()
        if _FENCE.match(line):
            in_fence = not in_fence
            close()
            continue
        if in_fence:
            code.append(line)
            continue
        if not stripped or stripped.startswith(("|", "#", "<!--")):
            close()
            continue
        if _LIST_ITEM.match(line):
            close()
        current.append(stripped)
    close()
    return paragraphs, code


def _prose_commands(paragraphs: list[str]) -> list[str]:
    """Inline code spans of the prose: commands written as `...` beside the text."""
    return [span for paragraph in paragraphs for span in _INLINE_CODE.findall(paragraph)]


def _commands(page: Path) -> list[str]:
    paragraphs, code = _split(page)
    # A command continued with a backslash is one line.
    joined = "\n".join(code).replace("\\\n", " ")
    return joined.splitlines() + _prose_commands(paragraphs)


def test_readme_is_short():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines, at most {README_MAX_LINES}"


@pytest.mark.parametrize("page", CURRENT_PAGES, ids=_rel)
def test_no_paragraph_is_a_wall_of_text(page):
    paragraphs, _ = _split(page)
    long = [(len(text), text[:80]) for text in paragraphs if len(text) > PARAGRAPH_MAX_CHARS]
    assert not long, f"{_rel(page)}: paragraphs over {PARAGRAPH_MAX_CHARS} characters: {long}"


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"`|\*|_(?=\W)|(?<=\W)_", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    anchors: set[str] = set()
    in_fence = False
    for line in page.read_text(encoding="utf-8").splitlines():
        if _FENCE.match(line):
            in_fence = not in_fence
        elif not in_fence and line.startswith("#"):
            anchors.add(_slug(line.lstrip("#")))
    return anchors


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_relative_links_resolve(page):
    text = page.read_text(encoding="utf-8")
    text = re.sub(r"```.*?```", "", text, flags=re.DOTALL)
    broken = []
    for target in _LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        resolved = (page.parent / path).resolve() if path else page
        if not resolved.exists():
            broken.append(target)
        elif anchor and resolved.suffix == ".md" and anchor not in _anchors(resolved):
            broken.append(f"{target} (no such heading)")
    assert not broken, f"{_rel(page)}: links that do not resolve: {broken}"


def _named_modules() -> dict[str, set[str]]:
    named: dict[str, set[str]] = {}
    for page in PAGES:
        if "archive" in page.relative_to(ROOT).parts:
            continue
        for command in _commands(page):
            for module in _MODULE.findall(command):
                named.setdefault(module, set()).add(_rel(page))
    return named


def test_the_docs_name_the_main_entry_points():
    named = _named_modules()
    for module in ("dgql_sb3.experiments.value_propagation", "dgql_sb3.experiments.grasping", "dgql_sb3.zoo"):
        assert module in named, f"no page names python -m {module}"


def _module_spec(name: str) -> ModuleSpec | None:
    """The spec ``python -m name`` would run, found without importing the packages above it.

    ``importlib.util.find_spec("a.b.c")`` imports ``a`` and ``a.b`` (torch, for ``dgql_sb3``); the path
    finder walks the same search path part by part instead. A package runs its ``__main__``.
    """
    parts = name.split(".")
    spec = importlib.util.find_spec(parts[0]) if parts[0] not in ("dgql_envs", "dgql_sb3") else None
    if spec is None:
        spec = PathFinder.find_spec(parts[0], [str(ROOT), *sys.path])
    for part in parts[1:]:
        if spec is None or spec.submodule_search_locations is None:
            return None
        spec = PathFinder.find_spec(part, list(spec.submodule_search_locations))
    if spec is not None and spec.submodule_search_locations is not None:
        return PathFinder.find_spec("__main__", list(spec.submodule_search_locations))
    return spec


def test_every_module_the_docs_run_exists():
    """Every ``python -m MODULE`` in a page's code (blocks and inline) names a runnable module."""
    named = _named_modules()
    missing = {module: sorted(pages) for module, pages in named.items() if _module_spec(module) is None}
    assert not missing, f"python -m of modules that do not exist (module: pages): {missing}"


def test_every_script_the_docs_run_exists():
    missing = {}
    for page in CURRENT_PAGES:
        for command in _commands(page):
            for script in _SCRIPT.findall(command):
                if not (ROOT / script).is_file():
                    missing.setdefault(script, set()).add(_rel(page))
    assert not missing, f"scripts named in the docs that are not in the checkout: {missing}"


def _declared_console_scripts() -> dict[str, str]:
    """``[project.scripts]`` of pyproject.toml (read by hand: tomllib is Python 3.11+)."""
    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    section = re.search(r"^\[project\.scripts\]\n(.*?)(?=^\[)", text, re.M | re.S)
    assert section, "pyproject.toml has no [project.scripts]"
    return dict(re.findall(r'^([\w-]+)\s*=\s*"([^"]+)"', section.group(1), re.M))


def test_every_console_script_the_docs_run_is_declared():
    scripts = _declared_console_scripts()
    named = {name for page in CURRENT_PAGES for command in _commands(page) for name in _CONSOLE.findall(command)}
    assert named, "no page names a console script"
    assert named <= set(scripts), f"console scripts named in the docs but not declared: {named - set(scripts)}"
    for target in scripts.values():
        module, _, function = target.partition(":")
        source = ROOT / (module.replace(".", "/") + ".py")
        assert source.is_file(), f"{target}: no {source.relative_to(ROOT)}"
        assert re.search(rf"^def {function}\(", source.read_text(encoding="utf-8"), re.M), f"{target}: no {function}()"


def test_the_demo_maker_the_readme_names_answers_help():
    """One cheap entry point run for real (the zoo's and the study's --help are in test_zoo.py, test_study.py)."""
    done = subprocess.run(
        [sys.executable, "-m", "dgql_envs.make_demos", "--help"], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "usage" in done.stdout.lower()


def test_the_index_lists_every_page():
    index = ROOT / "docs" / "index.md"
    linked = {(index.parent / target.partition("#")[0]).resolve() for target in _LINK.findall(index.read_text())}
    pages = {page.resolve() for page in PAGES if page.parent != ROOT and page != index}
    unlisted = sorted(str(page.relative_to(ROOT)) for page in pages - linked)
    assert not unlisted, f"pages that docs/index.md does not link: {unlisted}"
