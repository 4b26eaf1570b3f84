"""``torchrl-ood panel``: the generalisation panel — envs × policies × faults, each detector at one per-episode budget.

Runs one job per (env, policy) through the benchmark's job runner (in-process, ``--workers`` processes, or Ray at
``--ray-address``), resumable under ``--out`` (see :mod:`torchrl_ood.benchmark.panel_cells`); ``--half design``
measures the design half's faults only (tune on those), ``--half report`` the others. ``--export FILE`` writes
the rows with the split, config, seeds, policy records and provenance as a docs data file (``docs/data/panel.json``
feeds ``docs/panel.md`` through ``torchrl-ood docs-pages``), with the visibility oracle's rows where stored.
``--visibility N`` runs the visibility oracle (N episodes per fault, :mod:`~torchrl_ood.benchmark.panel_visibility`)
on the stored pairs instead of the detectors, cached under ``OUT/visibility``. ``--write-split FILE`` writes the
split alone.

Sizes: the default (full) is 20 train / 40 calibration / 20 held-out nominal episodes and 10 per fault, of at most
200 steps, 3 random policies per env plus the shipped one, PEDM (64, 64) × 5 members, 100 epochs; ``--quick`` is 2
envs, 1 policy, 3 faults, 30-step episodes and a tiny PEDM (about a minute).

Example:
    $ torchrl-ood panel --quick --out /tmp/panel-quick
    $ torchrl-ood panel --out /work/runs/panel --half design
    $ torchrl-ood panel --out /work/runs/panel --visibility 3
    $ torchrl-ood panel --out /work/runs/panel --export docs/data/panel.json
"""
from __future__ import annotations

import argparse
import functools
import datetime
import json
import shlex
import sys
from pathlib import Path

from torchrl_ood.benchmark.panel import ENVS, split, split_record
from torchrl_ood.benchmark.panel_cells import PanelConfig, check_run_dir, pair_job, result_rows
from torchrl_ood.benchmark.panel_detectors import detector_names, get_panel_detector
from torchrl_ood.benchmark.panel_policies import policy_names, policy_record
from torchrl_ood.benchmark.panel_visibility import RULE, VISIBLE, pair_visibility, visibility_rows
from torchrl_ood.benchmark.runner import run_jobs
from torchrl_ood.provenance import provenance

QUICK = dict(envs=["reacher", "dm-cartpole"], faults=["actuator_gain", "push", "sensor_offset"], random_policies=1,
             train=4, calibration=24, held_out=4, per_fault=3, max_steps=30, hidden=[16], members=2, max_epochs=3)


def panel_config(quick: bool = False, envs=None, faults=None, calibration: int | None = None) -> PanelConfig:
    """The full or ``quick`` config, restricted to ``envs`` / ``faults`` when given (names checked), with
    ``calibration`` nominal calibration episodes per (env, policy) when given."""
    config = PanelConfig(**QUICK) if quick else PanelConfig(envs=list(ENVS))
    if calibration is not None:
        config.calibration = calibration
    config.envs = list(envs or config.envs)
    config.faults = list(faults or config.faults)
    split(config.envs, config.faults)  # unknown env / fault names: ValueError listing the valid ones
    return config


def jobs(config: PanelConfig, out: str, detectors: list[str], half: str) -> list[tuple]:
    """One job per (env, policy), measuring the config's faults of ``half`` (``"all"``, ``"design"``, ``"report"``)."""
    halves = split(config.envs, config.faults)
    result = []
    for env in config.envs:
        faults = [f for f in config.faults if half == "all" or halves[env, f] == half]
        result += [(config.to_json(), out, env, p, detectors, faults, True)
                   for p in policy_names(env, config.random_policies)]
    return result


def visibility_jobs(config: PanelConfig, out: str, episodes: int) -> list[tuple]:
    """One visibility job per (env, policy), on the config's faults."""
    return [(config.to_json(), out, env, p, config.faults, episodes, True)
            for env in config.envs for p in policy_names(env, config.random_policies)]


def export(config: PanelConfig, out: str, detectors: list[str], command: str) -> dict:
    """The docs data file of the run under ``out``: rows, split, config, seeds, policies and provenance, and the
    visibility rows (with their rule) where any are stored."""
    pairs = [(e, p) for e in config.envs for p in policy_names(e, config.random_policies)]
    records = {f"{e}/{p}": policy_record(e, p) for e, p in pairs}
    visibility = [row for e, p in pairs for row in visibility_rows(out, e, p)]
    return {
        "command": command,
        "machine": "2-core shared CPU, 1 torch thread per job (see provenance)",
        "provenance": provenance(),
        "date": datetime.date.today().isoformat(),
        "config": json.loads(config.to_json()),
        "seeds": "episode i of a condition: crc32('panel/ENV/POLICY/CONDITION/i'); random policy I: "
                 "crc32('panel/ENV/I'); PEDM, calibration split and detectors: config.seed",
        "policies": {r["task"]: r["sha256"] for r in records.values() if "sha256" in r},
        "policy_records": records,
        "renderer": "torchrl_ood.apps.panel_report:render",
        "detectors": detectors,
        "split": split_record(),
        "rows": [row for e, p in pairs for row in result_rows(out, e, p, detectors)],
        **({"visibility": visibility, "visibility_rule": RULE, "visibility_threshold": VISIBLE} if visibility else {}),
    }


def _cli(parser: argparse.ArgumentParser, args) -> int:
    if args.write_split:
        record = {**split_record(), "provenance": provenance()}
        Path(args.write_split).write_text(json.dumps(record, indent=1) + "\n")
        return 0
    if args.out is None:
        parser.error("--out DIR is needed (or --write-split FILE)")
    detectors = args.detectors or detector_names(stored=args.export_only)
    for name in detectors:
        get_panel_detector(name)
    config = panel_config(args.quick, args.envs, args.faults, args.calibration)
    check_run_dir(Path(args.out), config)
    if args.visibility and not args.export_only:
        run_jobs(pair_visibility, visibility_jobs(config, args.out, args.visibility), workers=args.workers,
                 ray_address=args.ray_address, desc="panel visibility", progress=False)
    elif not args.export_only:
        run_jobs(pair_job, jobs(config, args.out, detectors, args.half), workers=args.workers,
                 ray_address=args.ray_address, desc="panel (env, policy)", progress=False)
    if args.export:
        command = "torchrl-ood " + " ".join(shlex.quote(a) for a in sys.argv[1:])
        data = export(config, args.out, detectors, command)
        Path(args.export).write_text(json.dumps(data, indent=1) + "\n")
        print(f"wrote {len(data['rows'])} rows to {args.export}")
    return 0


def register_cli(subparsers) -> None:
    """Add ``torchrl-ood panel``: the generalisation panel."""
    p = subparsers.add_parser("panel", help="the generalisation panel: envs x policies x faults, every detector",
                              description=__doc__.splitlines()[0].replace("``", ""))
    p.add_argument("--out", help="the run directory (episodes, models, results; a rerun resumes)")
    p.add_argument("--quick", action="store_true", help="the quick size (2 envs, 1 policy, 3 faults, short episodes)")
    p.add_argument("--envs", nargs="+", help="only these panel envs")
    p.add_argument("--faults", nargs="+", help="only these faults")
    p.add_argument("--detectors", nargs="+", help=f"only these detectors (registered: {', '.join(detector_names(stored=True))})")
    p.add_argument("--calibration", type=int, metavar="N",
                   help="nominal calibration episodes per (env, policy) (default 40; the first 40 are the default's)")
    p.add_argument("--half", choices=("all", "design", "report"), default="all", help="faults of this half only")
    p.add_argument("--workers", type=int, default=1, help="(env, policy) jobs in parallel processes")
    p.add_argument("--ray-address", help="run the jobs on this Ray cluster ('local' starts one)")
    p.add_argument("--visibility", type=int, metavar="N",
                   help="run the visibility oracle on N episodes per fault of the stored pairs (not the detectors)")
    p.add_argument("--export", help="write the docs data file (rows, split, config, provenance) here")
    p.add_argument("--export-only", action="store_true", help="with --export: write what is stored, run nothing")
    p.add_argument("--write-split", help="write the split (seed, rule, halves) to this file and exit")
    p.set_defaults(func=functools.partial(_cli, p))
