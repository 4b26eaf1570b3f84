"""Check the import contracts of pyproject.toml (``[tool.importlinter]``) with import-linter, on the installed layout.

``envs/`` and ``trainers/`` are installed as ``torchrl_ood.envs`` and ``torchrl_ood.trainers`` (pyproject's
``[tool.setuptools] package-dir``), but import-linter (grimp) reads one folder per top-level package: run on the
repository, it would see neither. This script lays the package out as it is installed, in a temporary folder (the
``.py`` files of each folder of ``package-dir`` copied to its package's place), and runs ``lint-imports`` there.

    python .ci/lint_imports.py     exit 0 when every contract is kept, 1 with import-linter's report otherwise

``tests/test_import_contracts.py`` runs it too, so the default test suite fails on a broken contract.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: import-linter depends on tomli there
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]


def package_dirs(root: Path = ROOT) -> dict[str, str]:
    """``package-dir`` of pyproject.toml: installed package name -> folder of the repository."""
    with open(root / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["tool"]["setuptools"]["package-dir"]


def _not_python(folder: str, names: list[str]) -> list[str]:
    return [n for n in names if n == "__pycache__" or not (n.endswith(".py") or os.path.isdir(os.path.join(folder, n)))]


def installed_layout(dest: Path, root: Path = ROOT) -> Path:
    """Copy the package's ``.py`` files into ``dest`` as they are installed; returns ``dest``."""
    for package, folder in sorted(package_dirs(root).items()):  # the parent package before its mapped children
        shutil.copytree(root / folder, dest / package.replace(".", "/"), ignore=_not_python, dirs_exist_ok=True)
    return dest


def lint(layout: Path, config: Path = ROOT / "pyproject.toml") -> subprocess.CompletedProcess:
    """``lint-imports`` (this Python's import-linter) on the package laid out in ``layout``, output captured."""
    command = "import sys; from importlinter.cli import lint_imports_command; sys.exit(lint_imports_command())"
    return subprocess.run([sys.executable, "-c", command, "--no-cache", str(config)], cwd=layout,
                          env={**os.environ, "PYTHONPATH": str(layout)}, capture_output=True, text=True)


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="torchrl-ood-layout-") as tmp:
        result = lint(installed_layout(Path(tmp)))
    print(result.stdout, end="")
    print(result.stderr, end="", file=sys.stderr)
    return result.returncode


if __name__ == "__main__":
    sys.exit(main())
