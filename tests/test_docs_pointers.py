"""Every pointer to a documentation page, in the package's code and on the site's pages, names a page that exists.

A pointer is a ``name.md`` / ``dir/name.md`` in a Python source file or on a page (a link included): it must name a
file relative to the page's folder, to ``docs/`` or to the repository root (``docs/name.md``). Files that a
command writes into a run directory (``tables.md``) and quoted paths in code (``"page.md"``, run by the code's
own tests) are not pointers.
"""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
SOURCES = [p for d in ("torchrl_ood", "envs", "trainers") for p in (ROOT / d).rglob("*.py")]
PAGES = [p for p in DOCS.rglob("*.md") if "_hooks" not in p.parts] + [ROOT / "README.md"]
RUN_DIRECTORY_FILES = {"tables.md"}
_POINTER = re.compile(r"(?<![\w/{}.*'\"-])((?:[\w-]+/)*[\w-]+\.md)\b")  # not a quoted path in code


def _missing(path: Path) -> list[str]:
    missing = []
    for name in _POINTER.findall(path.read_text(encoding="utf-8")):
        if name in RUN_DIRECTORY_FILES or name == "README.md":
            continue
        if not any((base / name).is_file() for base in (path.parent, DOCS, ROOT)):
            missing.append(f"{path.relative_to(ROOT)}: {name}")
    return missing


def test_every_page_pointer_resolves():
    """Mutation caught: a pointer to a page that is not in the repository (``paper-parameters.md`` before the page
    was added; ``DESIGN.md``, the team's notes, from a results page)."""
    missing = [m for p in SOURCES + PAGES for m in _missing(p)]
    assert not missing, "pointers to pages that do not exist:\n" + "\n".join(missing)
