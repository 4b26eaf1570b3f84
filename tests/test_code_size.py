"""Module and function sizes: no module over 500 lines, no function over 80, in the whole package."""
import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FOLDERS = ("torchrl_ood", "envs", "trainers")  # the installed package (pyproject's package-dir)
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80



def _modules():
    for folder in FOLDERS:
        for path in sorted((REPO / folder).rglob("*.py")):
            yield path.relative_to(REPO).as_posix(), path.read_text()


def test_no_module_over_500_lines():
    long = {rel: n for rel, source in _modules() if (n := len(source.splitlines())) > MAX_MODULE_LINES}
    assert not long, f"modules over {MAX_MODULE_LINES} lines: {long}"


def test_no_function_over_80_lines():
    long = {}
    for rel, source in _modules():
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1  # decorators excluded, docstring included
                if length > MAX_FUNCTION_LINES:
                    long[f"{rel}::{node.name}"] = length
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines: {long}"
