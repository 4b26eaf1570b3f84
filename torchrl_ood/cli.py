"""The ``torchrl-ood`` command line.

Each feature module that offers a command exposes ``register_cli(subparsers)``, which adds its sub-command and
sets ``func`` on it; this file only lists those modules.

Example:
    $ torchrl-ood --help
"""
from __future__ import annotations

import argparse
import importlib

_COMMAND_MODULES = [
    "torchrl_ood.demo",
    "torchrl_ood.detectors.bench_pedm",
    "torchrl_ood.benchmark.cli",
    "torchrl_ood.benchmark.dexter_bench",
    "torchrl_ood.trainers.td3",
    "torchrl_ood.envs.scenarios",
    "torchrl_ood.apps.fallback_eval",
    "torchrl_ood.sequential_eval",
    "torchrl_ood.soak",
    "torchrl_ood.apps.docs_pages",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchrl-ood", description=__doc__.splitlines()[0])
    subparsers = parser.add_subparsers(dest="command", required=True)
    for name in _COMMAND_MODULES:
        importlib.import_module(name).register_cli(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
