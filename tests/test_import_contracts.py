"""The package's structure, checked: the layer contract, no cycles, lazy imports only where they pay.

The contracts live in pyproject.toml (``[tool.importlinter]``) and run through ``.ci/lint_imports.py``, which lays
the package out as installed (``envs/`` -> ``torchrl_ood/envs``, ``trainers/`` -> ``torchrl_ood/trainers``) so
import-linter sees the whole of it. The layers are drawn on docs/design.md.
"""
import ast
import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

_spec = importlib.util.spec_from_file_location("lint_imports", REPO / ".ci" / "lint_imports.py")
lint_imports = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(lint_imports)

# Function-local imports are for the heavy optional libraries only (import cost, optional extras), each with a
# reason in a comment on its function's first local import.
HEAVY_OPTIONAL = {"sklearn", "tsfresh", "pandas", "pycatch22", "scipy", "statsmodels", "mujoco", "ray"}


@pytest.fixture(scope="module")
def layout(tmp_path_factory) -> Path:
    return lint_imports.installed_layout(tmp_path_factory.mktemp("layout"))


def test_import_contracts_are_kept(layout):
    """The layers and acyclic contracts of pyproject.toml hold on the whole installed package."""
    result = lint_imports.lint(layout)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-2000:]
    assert "0 broken" in result.stdout


def test_a_broken_contract_fails(tmp_path):
    """Mutations caught: a detector importing the benchmark (upwards), and a cycle between two env modules."""
    layout = lint_imports.installed_layout(tmp_path)
    with open(layout / "torchrl_ood" / "detectors" / "base.py", "a") as f:
        f.write("\nimport torchrl_ood.benchmark.registry  # deliberate violation\n")
    with open(layout / "torchrl_ood" / "envs" / "tasks.py", "a") as f:
        f.write("\nimport torchrl_ood.envs.safety  # deliberate cycle: safety -> tasks -> safety\n")
    result = lint_imports.lint(layout)
    assert result.returncode != 0
    assert "torchrl_ood.detectors is not allowed to import torchrl_ood.benchmark" in result.stdout
    assert "No cycles are allowed in torchrl_ood.envs" in result.stdout
    assert "0 kept, 2 broken" in result.stdout


def _python_files():
    """(path relative to the repository, path) of every module of the installed package."""
    for folder in lint_imports.package_dirs(REPO).values():
        for path in sorted((REPO / folder).rglob("*.py")):
            yield path.relative_to(REPO).as_posix(), path


def test_function_local_imports_are_heavy_optional_libraries_with_a_reason():
    wrong, unexplained = [], []
    for rel, path in _python_files():
        source = path.read_text()
        lines = source.splitlines()
        for node in ast.walk(ast.parse(source)):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            local = [n for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom))]
            for imp in local:
                names = [imp.module or ""] if isinstance(imp, ast.ImportFrom) else [a.name for a in imp.names]
                wrong += [f"{rel}:{imp.lineno} {name}" for name in names if name.split(".")[0] not in HEAVY_OPTIONAL]
            if local and "#" not in lines[local[0].lineno - 1]:
                unexplained.append(f"{rel}:{local[0].lineno}")
    assert not wrong, f"function-local imports of light or own modules (import them at module level): {wrong}"
    assert not unexplained, f"function-local imports without a one-line reason: {unexplained}"


def test_top_level_exports_are_their_modules_names():
    """``torchrl_ood._EXPORTS`` is the top-level selection: every name is in its module's ``__all__`` (one list
    per module, defined where the names are), and the detectors are exported whole."""
    import torchrl_ood

    for module, names in torchrl_ood._EXPORTS.items():
        exported = getattr(importlib.import_module(module), "__all__", names)  # a module without a list: its names
        assert set(names) <= set(exported), (module, set(names) - set(exported))
    assert set(torchrl_ood._EXPORTS["torchrl_ood.detectors"]) == set(sys.modules["torchrl_ood.detectors"].__all__)


def test_perturbations_names_are_one_list():
    """``torchrl_ood.transforms.__all__`` is the union of its modules' own lists, each name defined once."""
    from torchrl_ood import transforms
    from torchrl_ood.transforms import ood, perturbations, randomise

    assert transforms.__all__ == [*ood.__all__, *perturbations.__all__, *randomise.__all__]
    assert len(set(transforms.__all__)) == len(transforms.__all__)
    assert all(getattr(transforms, name) is not None for name in transforms.__all__)
