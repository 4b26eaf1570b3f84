"""MkDocs hook: give mkdocstrings a source tree in which ``torchrl_ood.envs`` and ``torchrl_ood.trainers`` exist.

pyproject.toml installs the top-level ``envs/`` and ``trainers/`` folders as ``torchrl_ood.envs`` and
``torchrl_ood.trainers`` (``[tool.setuptools] package-dir``). griffe, which mkdocstrings uses to read the
docstrings without importing the code, looks for submodules inside ``torchrl_ood/`` and would not find them. Before
the build, this hook mirrors the installed layout with symlinks under ``build/docs-src/`` (the ``paths`` of the
python handler in mkdocs.yml): ``torchrl_ood/*`` plus ``torchrl_ood/envs -> envs`` and
``torchrl_ood/trainers -> trainers``, read from pyproject.toml so that a new mapping needs no change here.
"""
from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TREE = ROOT / "build" / "docs-src"


def build_source_tree(root: Path = ROOT, tree: Path = TREE) -> Path:
    package_dir = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    if tree.exists():
        shutil.rmtree(tree)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.safetensors")
    for name, folder in sorted(package_dir.items(), key=lambda kv: kv[0].count(".")):
        target = tree.joinpath(*name.split("."))
        if target.exists():  # a subpackage folder inside its parent's folder (not the case today)
            shutil.rmtree(target)
        shutil.copytree(root / folder, target, ignore=ignore)
    return tree


def on_startup(command, dirty, **kwargs):
    # Before any plugin's on_config: mkdocstrings' python handler drops search paths that do not exist yet.
    build_source_tree()


def on_config(config, **kwargs):
    build_source_tree()  # again for every rebuild of `mkdocs serve`, which re-reads the sources
    return config
