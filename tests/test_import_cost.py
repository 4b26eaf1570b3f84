"""Import cost, checked structurally (issue 18, item 6): which modules an import loads, not how long it takes.

The figures (``python -X importtime``, medians of fresh interpreters) are in the issue's closing note; a timed
test would only measure the load of the shared machine. One fresh interpreter records ``sys.modules`` after each
stage: a bare ``import torchrl_ood``; every top-level name and ``torchrl_ood.envs``, against what
``import torchrl.envs`` (which OODTransform subclasses from) loads by itself.
"""
import json
import subprocess
import sys

import pytest

HEAVY = ("sklearn", "scipy", "pandas", "matplotlib", "dm_control", "gymnasium", "statsmodels", "tsfresh")

STAGES = """
import json, sys
def roots():
    return sorted({m.split(".")[0] for m in sys.modules})
out = {}
import torchrl_ood
out["bare"] = roots()
import torchrl, torchrl.envs
out["torchrl.envs"] = roots()
from torchrl_ood import *
import torchrl_ood.envs
out["all"] = roots()
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def loaded():
    out = subprocess.run([sys.executable, "-c", STAGES], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return {stage: set(mods) for stage, mods in json.loads(out.stdout.splitlines()[-1]).items()}


def test_bare_import_loads_neither_torchrl_envs_nor_any_backend(loaded):
    """Mutation caught: an eager import in ``torchrl_ood/__init__.py`` (the pre-issue-18 form loads torchrl.envs,
    MuJoCo and scikit-learn: checked)."""
    assert not loaded["bare"] & {"torchrl", "mujoco", *HEAVY}, loaded["bare"] & {"torchrl", "mujoco", *HEAVY}


def test_every_top_level_name_loads_no_heavy_dependency(loaded):
    """``from torchrl_ood import *`` plus ``torchrl_ood.envs`` load nothing heavy beyond what torchrl.envs loads.

    Mutation caught: a module-level ``from sklearn ... import`` in a detector or in metrics.py, or an env backend
    imported at module level (checked with classical.py's old imports)."""
    ours = loaded["all"] - loaded["torchrl.envs"]
    assert not ours & {"mujoco", "glfw", *HEAVY}, ours & {"mujoco", "glfw", *HEAVY}


def test_lazy_names_resolve_and_typos_fail():
    """Mutation caught: a name in ``__all__`` that its module does not define (a stale export table)."""
    import torchrl_ood

    for name in torchrl_ood.__all__:
        assert getattr(torchrl_ood, name) is not None
    assert "PEDM" in dir(torchrl_ood) and torchrl_ood.envs.get_task("cartpole").horizon == 200
    with pytest.raises(AttributeError, match="has no attribute 'PEMD'"):
        torchrl_ood.PEMD  # noqa: B018


def test_cli_help_imports_no_command_module_nor_torch():
    """Mutation caught: ``build_parser`` importing the command modules eagerly (the pre-lazy CLI imported all ten,
    and with them torch, torchrl, MuJoCo: 6-15 s for ``torchrl-ood --help``)."""
    probe = ("import sys, contextlib, io\nfrom torchrl_ood.cli import COMMANDS, main\n"
             "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
             "    try:\n        main(['--help'])\n    except SystemExit:\n        pass\n"
             "loaded = sorted(m for m in sys.modules if m.split('.')[0] == 'torch' or m in {v[0] for v in COMMANDS.values()})\n"
             "print(loaded, all(name in out.getvalue() for name in COMMANDS))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[-2] == "[] True"


def test_a_command_still_gets_its_own_options_lazily():
    """Mutation caught: a lazy stub that never loads the command's real parser (its options would be unknown)."""
    out = subprocess.run([sys.executable, "-m", "torchrl_ood.cli", "docs-pages", "--help"], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0 and "--check" in out.stdout, out.stderr
