"""The documentation cannot rot: every ```python block of docs/ runs, every docstring example runs as a doctest.

Snippets. Every fenced block tagged ``python`` (or ``py``) in ``docs/**/*.md`` is executed, in page order; the
blocks of one page share one namespace, so a later block may use what an earlier one defined. Each page runs in
a fresh temporary working directory with torch pinned to one thread. Markers, written as HTML comments (invisible
on the rendered site):

- ``<!-- docs-test: skip -->`` on the line before a block: never run that block (a fragment of a larger program;
  say why next to it). Blocks that are not Python at all are tagged ``bash`` / ``text`` instead.
- ``<!-- docs-test: slow -->`` on the line before a block: run it only with ``-m slow`` (a block that takes a
  while, e.g. one that starts worker processes).
- ``<!-- docs-test: skip-page -->`` anywhere on a page: run none of its blocks.
- ``<!-- docs-test: setup`` ... ``-->``: hidden Python run at that point of the page, for the fixtures a page's
  fragments assume (a policy, a fitted detector) without showing them to the reader.

Doctests. The ``>>>`` examples of every docstring of every module of the package (``torchrl_ood``, including the
installed ``torchrl_ood.envs`` and ``torchrl_ood.trainers``) run through :mod:`doctest`, one test per module,
with the module's globals (what ``pytest --doctest-modules`` does, but under the installed module names).

Run only these: ``python -m pytest -q tests/test_docs.py`` (the strict site build: ``-m slow``).
"""
from __future__ import annotations

import doctest
import importlib
import importlib.util
import pkgutil
import re
import shutil
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md") if "_hooks" not in p.parts)

SKIP = "<!-- docs-test: skip -->"
SLOW = "<!-- docs-test: slow -->"
SKIP_PAGE = "<!-- docs-test: skip-page -->"
_FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})[ \t]*(?P<info>[^\n`]*)$")
_SETUP = re.compile(r"<!--[ \t]*docs-test:[ \t]*setup[ \t]*\n(?P<code>.*?)-->", re.DOTALL)
_PYTHON = {"python", "py", "python3"}

# Pages written by others whose snippets are fragments of a larger program: the names they assume, defined before
# the page's first block. Prefer a `<!-- docs-test: setup ... -->` comment in the page itself; this table exists so
# that the test does not have to edit other people's pages.
PAGE_SETUP = {
    "perturbations.md": """
import functools
from torchrl.envs import GymEnv, ParallelEnv, TransformedEnv
from torchrl_ood import PEDM, OODTransform
from torchrl_ood.transforms import ActionOffset
policy = None                                                   # random actions
base = GymEnv("InvertedPendulum-v5")
detector = PEDM.fit(base.rollout(60, break_when_any_done=False).unsqueeze(0).expand(2, -1).clone(),
                    hidden=(16,), max_epochs=1, particles=8, progress=False)
detector.calibrate(base.rollout(30, break_when_any_done=False))
""",
    "sequential.md": """
import torch
from torchrl_ood.envs import make_env
env = make_env("cartpole", seed=0)
def _episodes(n, steps=25):
    return torch.stack([env.rollout(steps, break_when_any_done=False) for _ in range(n)])
train, calibration, held_out = _episodes(2), _episodes(3), _episodes(2)   # tiny: PEDM.fit(train) uses defaults
""",
}


@dataclass
class Block:
    page: str
    line: int  # 1-based line of the opening fence (or of the setup comment)
    code: str
    kind: str  # "python" | "setup"
    skip: bool = False
    slow: bool = False


def _fenced_blocks(lines: list[str]):
    """(opening line index, closing line index, indent, language) of every fenced block of a page."""
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, fence, info = m.group("indent"), m.group("fence"), m.group("info").strip()
        lang = info.split()[0].lstrip(".{").rstrip("}").lower() if info else ""
        j = i + 1
        while j < len(lines):
            close = _FENCE.match(lines[j])
            if close and close.group("fence")[0] == fence[0] and len(close.group("fence")) >= len(fence) \
                    and not close.group("info").strip():
                break
            j += 1
        yield i, j, indent, lang
        i = j + 1


def _prose(text: str) -> str:
    """The page with the bodies of its fenced blocks blanked (markers inside code blocks are examples, not markers)."""
    lines = text.splitlines()
    for i, j, _, _ in list(_fenced_blocks(lines)):
        lines[i : j + 1] = [""] * len(lines[i : j + 1])
    return "\n".join(lines)


def skips_page(text: str) -> bool:
    return any(line.strip() == SKIP_PAGE for line in _prose(text).splitlines())


def extract_blocks(text: str, page: str = "<page>") -> list[Block]:
    """The runnable blocks of a Markdown page, in order: fenced python blocks and hidden setup comments."""
    lines = text.splitlines()
    prose = _prose(text)
    found = [(prose.count("\n", 0, m.start()), Block(page, prose.count("\n", 0, m.start()) + 1,
              textwrap.dedent(m.group("code")), "setup")) for m in _SETUP.finditer(prose)]
    for i, j, indent, lang in _fenced_blocks(lines):
        if lang not in _PYTHON:
            continue
        body = [line[len(indent):] if line.startswith(indent) else line.lstrip() for line in lines[i + 1 : j]]
        k = i - 1
        while k >= 0 and not lines[k].strip():
            k -= 1
        marker = lines[k].strip() if k >= 0 else ""
        found.append((i, Block(page, i + 1, "\n".join(body) + "\n", "python", marker == SKIP, marker == SLOW)))
    return [block for _, block in sorted(found, key=lambda item: item[0])]


def _page_id(path: Path) -> str:
    return path.relative_to(DOCS).as_posix()


def _pages_with_code() -> list[Path]:
    return [p for p in PAGES if extract_blocks(p.read_text(), _page_id(p))]


def _run_page(page: Path, include_slow: bool) -> int:
    text = page.read_text()
    name = _page_id(page)
    namespace: dict = {"__name__": "__main__"}  # a page reads like a script: `if __name__ == "__main__":` runs
    setup = PAGE_SETUP.get(name)
    if setup:
        exec(compile(textwrap.dedent(setup), f"PAGE_SETUP[{name!r}]", "exec"), namespace)
    ran = 0
    for block in extract_blocks(text, name):
        if block.skip or (block.slow and not include_slow):
            continue
        try:
            exec(compile(block.code, f"docs/{name}:{block.line}", "exec"), namespace)
        except Exception as e:  # noqa: BLE001 - re-raised with the page and line
            raise AssertionError(f"docs/{name}, {block.kind} block at line {block.line} failed: {e!r}") from e
        ran += 1
    return ran


@pytest.mark.parametrize("page", _pages_with_code(), ids=_page_id)
def test_page_snippets_run(page: Path, tmp_path, monkeypatch):
    if skips_page(page.read_text()):
        pytest.skip(f"{_page_id(page)} opts out with {SKIP_PAGE}")
    monkeypatch.chdir(tmp_path)
    if not _run_page(page, include_slow=False):
        pytest.skip(f"every block of {_page_id(page)} is marked skip or slow")


@pytest.mark.slow
@pytest.mark.parametrize("page", [p for p in _pages_with_code() if any(b.slow for b in extract_blocks(p.read_text()))],
                         ids=_page_id)
def test_page_snippets_run_including_slow(page: Path, tmp_path, monkeypatch):
    """``-m slow``: the page again, with its blocks marked ``docs-test: slow``."""
    if skips_page(page.read_text()):
        pytest.skip(f"{_page_id(page)} opts out with {SKIP_PAGE}")
    monkeypatch.chdir(tmp_path)
    _run_page(page, include_slow=True)


# ----------------------------------------------------------------------------------------- the parser itself
def test_extract_blocks_markers():
    page = textwrap.dedent("""\
        # t
        ```python
        x = 1
        ```
        ```bash
        pip install nothing
        ```
        <!-- docs-test: skip -->

        ```python
        raise SystemExit
        ```
        <!-- docs-test: setup
        y = 2
        -->
        <!-- docs-test: slow -->
        ```python
        w = 3
        ```
        !!! note
            ```py title="indented"
            z = x + y
            ```
        ````text
        ```python
        not code
        ```
        <!-- docs-test: skip-page -->
        ````
        """)
    assert not skips_page(page)
    assert skips_page(page + "\n<!-- docs-test: skip-page -->\n")
    blocks = extract_blocks(page)
    assert [(b.kind, b.skip, b.slow, b.code.strip()) for b in blocks] == [
        ("python", False, False, "x = 1"), ("python", True, False, "raise SystemExit"),
        ("setup", False, False, "y = 2"), ("python", False, True, "w = 3"), ("python", False, False, "z = x + y")]


# ----------------------------------------------------------------------------------------- doctests
def package_modules() -> list[str]:
    """Every module of the installed package, including the mapped ``torchrl_ood.envs`` / ``.trainers``."""
    names = set()
    for root in ("torchrl_ood", "torchrl_ood.envs", "torchrl_ood.trainers"):
        pkg = importlib.import_module(root)
        names.add(root)
        for info in pkgutil.walk_packages(pkg.__path__, prefix=root + "."):
            names.add(info.name)
    return sorted(names)


# Docstring examples that fail today (their owners are told); xfail, not strict, so a fix shows up as XPASS.
KNOWN_DOCTEST_FAILURES: dict[str, str] = {}
# Modules whose examples take more than a few seconds here (they train): run with -m slow.
SLOW_DOCTEST_MODULES = {"torchrl_ood.trainers.td3", "torchrl_ood.apps.bench_trainer"}


def _doctest_params():
    return [pytest.param(m, marks=pytest.mark.slow) if m in SLOW_DOCTEST_MODULES else m for m in package_modules()]


@pytest.mark.parametrize("module", _doctest_params())
def test_docstring_examples(module: str, monkeypatch, tmp_path, request):
    monkeypatch.chdir(tmp_path)
    mod = importlib.import_module(module)
    tests = [t for t in doctest.DocTestFinder(exclude_empty=True).find(mod, module) if t.examples]
    tests = [t for t in tests if t.name == module or t.name.startswith(module + ".")]  # not re-exported objects
    if not tests:
        pytest.skip(f"{module} has no docstring examples")
    if module in KNOWN_DOCTEST_FAILURES:
        request.applymarker(pytest.mark.xfail(reason=KNOWN_DOCTEST_FAILURES[module], strict=False))
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    failures = []
    for t in sorted(tests, key=lambda t: t.lineno or 0):
        out: list[str] = []
        result = runner.run(t, out=out.append)
        if result.failed:
            failures.append("".join(out))
    assert not failures, f"{len(failures)} failing docstring example(s) in {module}:\n" + "\n".join(failures)


# ----------------------------------------------------------------------------------------- the site
def _api_identifiers() -> set[str]:
    found = set()
    for page in (DOCS / "api").glob("*.md"):
        found |= set(re.findall(r"^:::[ \t]+([\w.]+)", page.read_text(), re.MULTILINE))
    return found


def _tracked_files() -> set[Path] | None:
    """Files under version control (None outside a git checkout): a module still being written is not checked."""
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, timeout=30, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return {(ROOT / line).resolve() for line in out.stdout.splitlines()}


def test_every_public_module_has_an_api_page():
    """A new public module needs a ``::: torchrl_ood.x`` entry under docs/api/ (and a nav entry in mkdocs.yml)."""
    documented = _api_identifiers()
    tracked = _tracked_files()
    public = [m for m in package_modules() if not any(part.startswith("_") for part in m.split("."))
              and (tracked is None or Path(importlib.util.find_spec(m).origin).resolve() in tracked)]
    missing = [m for m in public if m not in documented and not any(d.startswith(m + ".") for d in documented)]
    assert not missing, f"public modules without an API page under docs/api/: {missing}"


def test_api_identifiers_import():
    for ident in sorted(_api_identifiers()):
        module, _, attr = ident, "", ""
        while True:
            try:
                obj = importlib.import_module(module)
                break
            except ModuleNotFoundError:
                module, _, tail = module.rpartition(".")
                attr = f"{tail}.{attr}".strip(".")
                assert module, f"docs/api: cannot import {ident}"
        for part in filter(None, attr.split(".")):
            obj = getattr(obj, part)


def test_nav_lists_existing_pages():
    """Every page named in mkdocs.yml's nav exists (the strict build fails otherwise)."""
    nav = (ROOT / "mkdocs.yml").read_text().split("\nnav:", 1)[1]
    pages = re.findall(r"([\w./-]+\.md)\s*$", nav, re.MULTILINE)
    assert pages, "no pages in the nav"
    missing = [p for p in pages if not (DOCS / p).is_file()]
    assert not missing, f"nav entries without a page: {missing}"


def test_every_cli_command_is_listed():
    from torchrl_ood.cli import build_parser

    parser = build_parser()
    commands = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices
    page = (DOCS / "api" / "cli.md").read_text()
    missing = [c for c in commands if f"torchrl-ood {c} " not in page]
    assert not missing, f"docs/api/cli.md does not list: {missing}"


@pytest.mark.slow
def test_mkdocs_build_strict(tmp_path):
    """The site builds with warnings as errors (what .ci/run does after the tests)."""
    if shutil.which("mkdocs") is None:
        pytest.skip('mkdocs is not installed: python -m pip install -e ".[docs]"')
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    html = (tmp_path / "site" / "api" / "detectors" / "index.html").read_text()
    assert 'id="torchrl_ood.detectors.pedm.PEDM"' in html
