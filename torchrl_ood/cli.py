"""The ``torchrl-ood`` command line: out-of-distribution detection for RL agents, one sub-command per job.

Building the parser imports no command module (nor torch): ``torchrl-ood --help`` lists :data:`COMMANDS` at once,
and ``torchrl-ood <command> ...`` imports that command's module, whose ``register_cli(subparsers)`` adds its
options and sets ``func``.

Example:
    $ torchrl-ood --help
    $ torchrl-ood demo --help
"""
from __future__ import annotations

import argparse
import importlib

#: command -> (module that implements it, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("torchrl_ood.apps.demo", "fit the monitor on nominal episodes and watch perturbed ones (the main job)"),
    "scenarios": ("torchrl_ood.apps.scenarios", "list the perturbation scenarios of the task suite"),
    "train-policy": ("torchrl_ood.apps.train_policy", "train a TD3 policy on a task of the suite"),
    "bench-trainer": ("torchrl_ood.apps.bench_trainer", "TD3 trainer frames/s vs a plain hand-written TD3 loop"),
    "benchmark": ("torchrl_ood.apps.benchmark", "the paper's evaluation protocol: Tables 1-5 and Figs 1-4"),
    "fallback-eval": ("torchrl_ood.apps.fallback_eval",
                      "guarded control vs primary and fallbacks alone, per severe fault"),
    "sequential-eval": ("torchrl_ood.apps.sequential_eval",
                        "per-step PEDM vs CUSUM / EWMA / window detection on a task"),
    "bench-detector": ("torchrl_ood.apps.bench_detector", "scoring, online-overhead and training speed benchmarks"),
    "soak": ("torchrl_ood.apps.soak", "long monitored run on a batched env: memory and steps/s, start vs end"),
    "bench-dexter": ("torchrl_ood.apps.bench_dexter",
                     "DEXTER and the package's detectors on AR-noise and severe scenarios"),
    "visibility": ("torchrl_ood.apps.visibility",
                   "how visible each scenario of a task is from transitions (the simulator's counterfactual)"),
    "panel": ("torchrl_ood.apps.panel", "the generalisation panel: envs x policies x faults, every detector"),
    "docs-pages": ("torchrl_ood.apps.docs_pages",
                   "rewrite the generated blocks of the docs pages from docs/data/ (--check: verify)"),
}


class _LazyCommands(dict):
    """The sub-parsers by command name; a command's real parser is built (its module imported) on first lookup."""

    def __init__(self, prog: str):
        super().__init__()
        self._prog = prog

    def __getitem__(self, name: str) -> argparse.ArgumentParser:
        parser = super().__getitem__(name)
        if getattr(parser, "_lazy_stub", False):
            owner = argparse.ArgumentParser(prog=self._prog)
            subparsers = owner.add_subparsers()
            importlib.import_module(COMMANDS[name][0]).register_cli(subparsers)
            parser = subparsers.choices[name]
            dict.__setitem__(self, name, parser)
        return parser


def build_parser() -> argparse.ArgumentParser:
    """The ``torchrl-ood`` parser; each command's options are loaded when that command is parsed."""
    description = __doc__.splitlines()[0].replace("``", "").replace(":data:", "")  # plain text, not reST
    parser = argparse.ArgumentParser(prog="torchrl-ood", description=description)
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="command")
    lazy = _LazyCommands(parser.prog)
    for name, (_, help_text) in COMMANDS.items():
        stub = subparsers.add_parser(name, help=help_text, add_help=False)
        stub._lazy_stub = True
        dict.__setitem__(lazy, name, stub)
    subparsers._name_parser_map = subparsers.choices = lazy
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
