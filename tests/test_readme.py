"""README.md and docs/*.md as a reader meets them: every fenced block as a CommonMark parser sees it (markdown-it-py,
the parser GitHub's renderer follows for fences and headings), every link to a page or heading of the project
resolved, and every bash and Python block run, in page order, in a folder holding the demo's output, as a user
would type them: bash line by line, Python blocks saved as script files and run with `python FILE`. The README's
install lines are the ones .ci/run runs (checked, not re-run here: the session's demo run stands for the first)."""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from markdown_it import MarkdownIt

REPO = Path(__file__).resolve().parents[1]
FIRST_PAGES = ["README.md", "docs/cluster.md", "docs/cli.md", "docs/evaluation.md", "docs/python.md",
               "docs/loaders.md"]  # run order (the cluster's block early, while no other test runs Ray)
PAGES = FIRST_PAGES + sorted(str(p.relative_to(REPO)) for p in (REPO / "docs").glob("*.md")
                             if str(p.relative_to(REPO)) not in FIRST_PAGES)
LANGUAGES = {"bash", "python", "text"}  # text: shown, not run
FENCE_LINE = re.compile(r"^ {0,3}(`{3,}|~{3,})")
PARSER = MarkdownIt("commonmark")


@dataclass(frozen=True)
class Block:
    page: str
    index: int  # among the page's fences
    line: int  # 1-based, of the opening fence
    language: str
    body: str

    @property
    def name(self) -> str:
        return f"{self.page}:{self.line}"


def _tokens(page: str):
    return PARSER.parse((REPO / page).read_text())


def _blocks(page: str) -> list[Block]:
    fences = [t for t in _tokens(page) if t.type == "fence"]
    return [Block(page, i, t.map[0] + 1, t.info.strip(), t.content) for i, t in enumerate(fences)]


BLOCKS = [b for page in PAGES for b in _blocks(page)]
RUN = [b for b in BLOCKS if b.language in ("bash", "python") and not (b.page == "README.md" and b.index == 0)]


def test_the_first_block_is_install_and_demo_then_the_ci_line():
    first = _blocks("README.md")[0]
    lines = first.body.strip().splitlines()
    assert first.language == "bash" and lines[0] == "pip install -e . && handdata demo"
    ci = (REPO / ".ci" / "run").read_text()  # .ci/run finds both lines by these patterns (grep -E), and runs them
    patterns = re.findall(r"^\w+=\$\(readme_line '([^']+)'\)$", ci, flags=re.M)
    assert patterns == [r"^pip install -e \. && handdata demo$", r"^pip install .*python -m pytest"]
    readme = (REPO / "README.md").read_text().splitlines()
    assert [next(line for line in readme if re.search(p, line)) for p in patterns] == lines[:2]
    assert re.match(r"^pip install torch==2\.13\.0 uv && uv pip install -e \"\.\[dev,hf,torch,ray,aria\]\" && "
                    r"python -m pytest -q -n auto --dist loadfile -m \"not slow\"$", lines[1])


@pytest.mark.parametrize("page", PAGES)
def test_every_fence_and_heading_is_what_it_looks_like(page):
    """A line that looks like a fence opens or closes one for the parser (``` followed by prose closes nothing: the
    rest of the page would render as code), every fence is closed and names its language, no block is code by
    indentation alone, and every line that looks like a heading is one."""
    text = (REPO / page).read_text()
    lines = text.splitlines()
    tokens = _tokens(page)
    fences = [t for t in tokens if t.type == "fence"]
    boundaries = {t.map[0] for t in fences} | {t.map[1] - 1 for t in fences}
    looks = {i for i, line in enumerate(lines) if FENCE_LINE.match(line)}
    assert looks == boundaries, f"{page}: lines {sorted(n + 1 for n in looks ^ boundaries)} look like fences but are not"
    for fence in fences:
        closing = lines[fence.map[1] - 1].strip() if fence.map[1] - 1 > fence.map[0] else ""
        assert closing and set(closing) == {fence.markup[0]}, f"{page}:{fence.map[0] + 1}: the fence is not closed"
        assert fence.info.strip() in LANGUAGES, f"{page}:{fence.map[0] + 1}: fence language {fence.info!r}"
    assert not [t for t in tokens if t.type == "code_block"], f"{page}: an indented code block"
    in_fence = {i for t in fences for i in range(t.map[0], t.map[1])}
    headings = {t.map[0] for t in tokens if t.type == "heading_open"}
    looks_like_heading = {i for i, line in enumerate(lines) if re.match(r"^#{1,6} ", line) and i not in in_fence}
    assert looks_like_heading == headings, f"{page}: lines {sorted(n + 1 for n in looks_like_heading ^ headings)}"


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(page: str) -> set[str]:
    tokens = _tokens(page)
    return {_slug(tokens[i + 1].content) for i, t in enumerate(tokens) if t.type == "heading_open"}


def _links(tokens):
    for token in tokens:
        if token.type == "link_open":
            yield token.attrs["href"]
        yield from _links(token.children or [])


@pytest.mark.parametrize("page", PAGES)
def test_every_link_into_the_project_resolves(page):
    for href in _links(_tokens(page)):
        if re.match(r"^[a-z]+://", href):
            continue
        target, _, anchor = href.partition("#")
        path = ((REPO / page).parent / target).resolve() if target else REPO / page
        assert path.exists() and path.is_relative_to(REPO), f"{page}: {href}"
        if anchor:
            assert anchor in _anchors(str(path.relative_to(REPO))), f"{page}: {href} names no heading"


def test_the_readme_links_every_page():
    linked = {((REPO / "README.md").parent / h.partition("#")[0]).resolve() for h in _links(_tokens("README.md"))}
    assert {REPO / p for p in PAGES if p != "README.md"} <= linked


def _env() -> dict:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"  # handdata, ray: this venv's
    return env


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, demo_dir):
    """A folder where `handdata demo` ran: a copy of the session's run (the blocks below write into it)."""
    folder = tmp_path_factory.mktemp("readme")
    shutil.copytree(demo_dir, folder / "demo", symlinks=True)
    (folder / "scripts").mkdir()
    return folder


# Python blocks that need an extra: a leg of CI without it (Python 3.10: no torch wheel) skips them, and says so
EXTRAS = {"torch": re.compile(r"^\s*(import|from) torch\b", re.M), "ray": re.compile(r"^ray start\b", re.M)}

# The tour's convert(..., workers=2) at a script's top level: the worker start re-runs the script's __main__
# (issue 29, item 5, on branch rel-compat). Strict: the day it passes, this mark must go.
@pytest.mark.slow  # commands and scripts, seconds each (a Ray cluster among them): CI runs them
@pytest.mark.parametrize("block", [pytest.param(b, id=b.name) for b in RUN])
def test_each_block_runs(workdir, block, request):
    for extra, uses in EXTRAS.items():
        if uses.search(block.body) and importlib.util.find_spec(extra) is None:
            pytest.skip(f"{block.name} needs the {extra} extra, not installed here")
    starts_ray = EXTRAS["ray"].search(block.body)
    if starts_ray:
        request.getfixturevalue("ray_turn")  # its `ray stop` ends every Ray process of the machine
    if block.language == "bash":
        try:
            for line in block.body.strip().splitlines():
                result = subprocess.run(["bash", "-c", f"set -o pipefail; {line}"], cwd=workdir, env=_env(),
                                        capture_output=True, text=True, timeout=600)
                assert result.returncode == 0, f"{block.name}: {line}\n{result.stdout}\n{result.stderr}"
                assert "Traceback" not in result.stderr, f"{block.name}: {line}\n{result.stderr}"
        finally:  # a `ray start` that failed half-way (e.g. timed out on a loaded machine) leaves its GCS running
            if starts_ray:
                subprocess.run(["bash", "-c", "ray stop --force"], env=_env(), capture_output=True, timeout=120)
    else:
        script = workdir / "scripts" / f"{block.page.replace('/', '_').removesuffix('.md')}_{block.index}.py"
        script.write_text(block.body)
        result = subprocess.run([sys.executable, str(script)], cwd=workdir, env=_env(), capture_output=True,
                                text=True, timeout=600)
        assert result.returncode == 0, f"{block.name}\n{block.body}\n{result.stdout}\n{result.stderr}"
        assert "Traceback" not in result.stderr, f"{block.name}\n{result.stderr}"


def test_every_command_is_covered():
    """The commands the pages name are all in blocks these tests run (no command hidden in prose)."""
    text = "\n".join((REPO / page).read_text() for page in PAGES)
    inline = set(re.findall(r"`(handdata [a-z][a-z-]*)[^`]*`", text))
    run = " ".join(b.body for b in BLOCKS if b.language == "bash")  # with the first: .ci/run and the demo run it
    missing = {c for c in inline if c not in run}
    assert not missing, missing
