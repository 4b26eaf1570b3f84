r"""``torchrl-ood docs-pages``: rewrite the generated blocks of the docs pages from the committed result data.

A page marks each generated part as::

    <!-- BEGIN GENERATED NAME -->
    ...markdown written by the renderer...
    <!-- END GENERATED NAME -->

and ``docs/data/NAME.json`` holds the data: the run's ``command``, ``machine``, ``date``, ``config``, ``seeds``,
``policies`` (policy file stem -> SHA-256 of the file used), the ``renderer`` (``"module:function"``, a function
``render(data) -> str``) and whatever rows the renderer reads. ``--check`` rewrites nothing and fails when a page
differs from its regeneration, when a data file lacks a required field, or when a recorded policy hash is not the
hash of the policy shipped today (a re-shipped policy needs its pages regenerated). Renderers also receive
``data["_data_dir"]`` (to read further files there) and ``data["_name"]``. A renderer whose block links to files
it draws (figures) returns a :class:`Rendered`: the markdown and a :class:`PageFile` per file, which is current
while it holds its ``stamp`` (the SHA-256 of the data drawn) and is redrawn otherwise; ``--check`` compares the
stamp, not the drawing.

Example:
    >>> import json, tempfile
    >>> docs = Path(tempfile.mkdtemp()); (docs / "data").mkdir()
    >>> _ = (docs / "page.md").write_text("<!-- BEGIN GENERATED demo -->\nold\n<!-- END GENERATED demo -->\n")
    >>> run = dict(command="cmd", machine="m", date="d", config={}, seeds=[], policies={})
    >>> _ = (docs / "data" / "demo.json").write_text(json.dumps(dict(run, renderer="json:dumps")))
    >>> [p.name for p in stale_pages(docs, write=True)], stale_pages(docs)
    (['page.md'], [])
"""
from __future__ import annotations

import argparse
import importlib
import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

from torchrl_ood.trainers.loader import policy_sha256, shipped_policies

REQUIRED_FIELDS = ("command", "machine", "date", "config", "seeds", "policies", "renderer")
DEFAULT_DOCS = Path(__file__).resolve().parents[2] / "docs"
_BLOCK = re.compile(r"(<!-- BEGIN GENERATED (?P<name>[\w.-]+) -->\n)(?P<body>.*?)(<!-- END GENERATED (?P=name) -->)",
                    re.S)


class StaleDocsError(RuntimeError):
    """A generated docs block differs from its data, or its data is incomplete or names an outdated policy."""


class PageFile(NamedTuple):
    """A file that a generated block links to, at ``path`` under the docs directory: current while its text holds
    ``stamp``, written by ``draw(path)`` otherwise.

    Example:
        >>> PageFile("img/a.svg", "data sha256 0f1e", lambda path: path.write_text("<svg>data sha256 0f1e</svg>"))[0]
        'img/a.svg'
    """
    path: str
    stamp: str
    draw: Callable[[Path], object]


class Rendered(NamedTuple):
    """What a renderer returns when its block links to files it draws: the block's markdown and those files.

    Example:
        >>> Rendered("![a](img/a.svg)", ()).markdown
        '![a](img/a.svg)'
    """
    markdown: str
    files: tuple[PageFile, ...] = ()


def load_data(data_dir: Path, name: str) -> dict:
    """The result data of block ``name``, checked for the fields every result file records."""
    path = data_dir / f"{name}.json"
    if not path.is_file():
        raise StaleDocsError(f"generated block {name!r} has no data file {path}")
    data = json.loads(path.read_text())
    missing = [f for f in REQUIRED_FIELDS if f not in data]
    if missing:
        raise StaleDocsError(f"{path} lacks {', '.join(missing)} (every result file records {REQUIRED_FIELDS})")
    return data


def outdated_policies(data: dict) -> list[str]:
    """The recorded policies whose SHA-256 is not that of the policy file shipped under the same name."""
    shipped = set(shipped_policies())
    current = {stem: policy_sha256(stem) if stem in shipped else None for stem in data["policies"]}
    return [f"{stem} (recorded {sha[:12]}, shipped {str(current[stem])[:12]})"
            for stem, sha in data["policies"].items() if current[stem] != sha]


def _renderer(spec: str) -> Callable[[dict], "str | Rendered"]:
    module, _, function = spec.partition(":")
    return getattr(importlib.import_module(module), function)


def render_page(text: str, data_dir: Path, files: list[PageFile] | None = None) -> str:
    """``text`` with every generated block rewritten from its data; the files the blocks draw are appended to
    ``files``."""
    def replace(match: re.Match) -> str:
        data = {**load_data(data_dir, match["name"]), "_data_dir": str(data_dir), "_name": match["name"]}
        out = _renderer(data["renderer"])(data)
        if isinstance(out, Rendered):
            out, drawn = out
            if files is not None:
                files.extend(drawn)
        return match.group(1) + out.rstrip("\n") + "\n" + match.group(4)

    return _BLOCK.sub(replace, text)


def _stale_file(docs_dir: Path, file: PageFile, write: bool) -> Path | None:
    path = docs_dir / file.path
    if path.is_file() and file.stamp in path.read_text():
        return None
    if write:
        path.parent.mkdir(parents=True, exist_ok=True)
        file.draw(path)
    return path


def stale_pages(docs_dir: Path, write: bool = False) -> list[Path]:
    """Pages under ``docs_dir`` whose generated blocks differ from their regeneration, and files drawn by the blocks
    that lack their stamp (all rewritten if ``write``).

    Raises ``StaleDocsError`` when a block's data is missing or incomplete, or records an outdated policy.
    """
    data_dir = docs_dir / "data"
    stale = []
    for page in sorted(docs_dir.rglob("*.md")):
        text = page.read_text()
        for name in {m["name"] for m in _BLOCK.finditer(text)}:
            outdated = outdated_policies(load_data(data_dir, name))
            if outdated:
                raise StaleDocsError(f"{page.name}: block {name!r} was produced with policies that are no longer "
                                     f"shipped: {'; '.join(outdated)}; rerun its command and regenerate")
        files: list[PageFile] = []
        new = render_page(text, data_dir, files)
        if new != text:
            stale.append(page)
            if write:
                page.write_text(new)
        stale += [path for f in files if (path := _stale_file(docs_dir, f, write)) is not None]
    return stale


def register_cli(subparsers) -> None:
    p = subparsers.add_parser("docs-pages", help="rewrite the generated blocks of the docs pages from docs/data/",
                              description="Rewrite every generated block of the docs pages from its committed result "
                                          "data (docs/data/NAME.json).")
    p.add_argument("--docs", type=Path, default=DEFAULT_DOCS, help="docs directory (default: %(default)s)")
    p.add_argument("--check", action="store_true", help="rewrite nothing; exit 1 when a page is stale")
    p.set_defaults(func=_cmd)


def _cmd(args: argparse.Namespace) -> int:
    try:
        stale = stale_pages(args.docs, write=not args.check)
    except StaleDocsError as e:
        print(f"error: {e}")
        return 1
    for page in stale:
        print(f"{'stale' if args.check else 'rewrote'}: {page}")
    return 1 if (args.check and stale) else 0
