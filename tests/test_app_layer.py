"""The applications sit on top: no module outside ``torchrl_ood/apps/`` imports ``torchrl_ood.apps``.

Every module of ``torchrl_ood``, ``torchrl_ood.envs`` and ``torchrl_ood.trainers`` is parsed (not imported), and
every ``import`` statement counts, function-local ones included. The command table (``torchrl_ood.cli.COMMANDS``)
names the command modules as strings and imports them on demand: that is the one way in.
"""
from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

from torchrl_ood.cli import COMMANDS

APPS = "torchrl_ood.apps"
ROOTS = ("torchrl_ood", "torchrl_ood.envs", "torchrl_ood.trainers")


def _library_modules() -> dict[str, Path]:
    """Installed module name -> source file, for every module of the three roots outside ``apps/``."""
    modules = {}
    for root in ROOTS:
        folder = Path(importlib.import_module(root).__file__).parent
        for path in sorted(folder.rglob("*.py")):
            parts = path.relative_to(folder).with_suffix("").parts
            name = ".".join((root, *parts[:-1], *([] if parts[-1] == "__init__" else [parts[-1]])))
            if name == APPS or name.startswith(APPS + "."):
                continue
            modules.setdefault(name, path)
    return modules


def imported_modules(source: str) -> list[tuple[int, str]]:
    """``(line, module)`` of every import in ``source``, at any depth; ``from a import b`` gives ``a.b`` too.

    Example:
        >>> imported_modules("def f():\\n    from torchrl_ood import apps\\n")
        [(2, 'torchrl_ood'), (2, 'torchrl_ood.apps')]
    """
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found.append((node.lineno, node.module))
            found += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return found


def _imports_apps(module: str) -> bool:
    return module == APPS or module.startswith(APPS + ".")


def test_the_library_modules_are_found():
    modules = _library_modules()
    assert {"torchrl_ood.cli", "torchrl_ood.envs.make", "torchrl_ood.trainers.loader",
            "torchrl_ood.benchmark.episodes"} <= set(modules)
    assert not any(_imports_apps(name) for name in modules)


def test_the_finder_sees_function_local_and_from_imports():
    source = "import os\n\ndef f():\n    from torchrl_ood.apps.demo import run_demo\n\nfrom torchrl_ood import apps\n"
    assert sorted({line for line, module in imported_modules(source) if _imports_apps(module)}) == [4, 6]


@pytest.mark.parametrize("module", sorted(_library_modules()))
def test_no_library_module_imports_an_application(module):
    path = _library_modules()[module]
    offending = [f"{path.name}:{line} imports {name}" for line, name in imported_modules(path.read_text())
                 if _imports_apps(name)]
    assert not offending, f"{module} imports the applications (only torchrl_ood/apps/ may): {offending}"


def test_every_command_lives_in_apps():
    outside = {command: module for command, (module, _) in COMMANDS.items() if not _imports_apps(module)}
    assert not outside, f"commands whose module is not in torchrl_ood/apps/: {outside}"
