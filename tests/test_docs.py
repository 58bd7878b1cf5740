"""The documentation as tests.

* Every ```python block of README.md and docs/*.md runs as pasted: in-process with ``exec``,
  each file's blocks in order in one namespace (a later block may use an earlier one's names).
  A snippet that stops working fails here, with the Markdown file and line in the traceback. A
  block that should not run is fenced as ```text or ```console instead.
* README.md holds at most 250 lines and no commit hash or date (the git log holds the history).
* Every relative link and image in README.md and docs/*.md names a file that exists, and every
  ``calm_jax.<name>`` and repository path written in backticks there names a module, attribute
  or file that exists (so the docs follow the code when it moves).

Cost: the blocks compile a few small programs (the filter alone twice, the safety layer, a
1 s environment loop, a 2 s six-run batched rollout): about 30 s on a 2-core machine (README
18 s, docs/sweeps.md 7 s, docs/filter.md 3 s; up to twice that under load), nearly all of it
compilation. The text checks take under a second. Keep new blocks to tiny horizons and shapes
already compiled here: each distinct rollout or jit compile costs 5-10 s.
"""

import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
README_MAX_LINES = 250

FENCE = re.compile(r"^```([\w-]*)[^\n]*\n(.*?)^```[ \t]*$", re.S | re.M)
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
CODE_SPAN = re.compile(r"`([^`\n]+)`")
DOTTED = re.compile(r"(?<![\w.])calm_jax(?:\.[A-Za-z_]\w*)+")
REPO_PATH = re.compile(
    r"(?<![\w./<-])((?:calm_jax|conf|tests|experiments|hydra_plugins|docs)/[\w./-]*[\w/])")
SHORT_PATH = re.compile(r"(?<![\w./<-])((?:\w+/)+\w+\.(?:py|yaml))\b")
COMMIT_LIKE = re.compile(r"\b(?=[0-9a-f]*[0-9])(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}\b")
ISO_DATE = re.compile(r"\b\d{4}-\d{2}-\d{2}\b")


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def python_blocks(path: Path) -> list[tuple[int, str]]:
    """The ```python blocks of a Markdown file: (line of the block's first line, code)."""
    text = path.read_text()
    return [(text.count("\n", 0, m.start(2)) + 1, m.group(2))
            for m in FENCE.finditer(text) if m.group(1) == "python"]


WITH_CODE = [p for p in DOCS if python_blocks(p)]


def test_the_docs_have_python_to_run():
    assert ROOT / "README.md" in WITH_CODE


@pytest.mark.parametrize("path", WITH_CODE, ids=_rel)
def test_python_blocks_run_as_pasted(path):
    """One namespace per file, the blocks in order; each block compiled under the Markdown
    file's name, padded so that a traceback's line numbers are the file's."""
    ns = {"__name__": f"docs:{_rel(path)}"}
    for line, code in python_blocks(path):
        exec(compile("\n" * (line - 1) + code, _rel(path), "exec"), ns)  # noqa: S102


def test_readme_is_short_and_has_no_history():
    text = (ROOT / "README.md").read_text()
    n = len(text.splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines (at most {README_MAX_LINES})"
    assert not COMMIT_LIKE.findall(text), "commit-like tokens in README.md"
    assert not ISO_DATE.findall(text), "dates in README.md"


@pytest.mark.parametrize("path", DOCS, ids=_rel)
def test_links_resolve(path):
    missing = []
    for target in LINK.findall(path.read_text()):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue  # a URL or an anchor in the same file
        if not (path.parent / target.split("#")[0]).exists():
            missing.append(target)
    assert not missing, f"{_rel(path)} links to missing files: {missing}"


def _resolves(dotted: str) -> bool:
    """calm_jax.a.b.c: the longest importable module prefix, then attributes."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        try:
            for name in parts[i:]:
                obj = getattr(obj, name)
        except AttributeError:
            return False
        return True
    return False


@pytest.mark.parametrize("path", DOCS, ids=_rel)
def test_named_code_exists(path):
    """Names in backticks: ``calm_jax.x.y`` imports; a repository path, or a module path below
    ``calm_jax/`` such as ``model/margin.py``, is a file or folder."""
    spans = CODE_SPAN.findall(path.read_text())
    bad_names = sorted({d for s in spans for d in DOTTED.findall(s) if not _resolves(d)})
    paths = {p for s in spans for p in REPO_PATH.findall(s) + SHORT_PATH.findall(s)}
    bad_paths = sorted(p for p in paths
                       if not (ROOT / p).exists() and not (ROOT / "calm_jax" / p).exists())
    assert not bad_names and not bad_paths, (
        f"{_rel(path)} names what does not exist: {bad_names + bad_paths}")
