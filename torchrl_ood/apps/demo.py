"""The main job: fit the monitor on nominal episodes of the shipped policy and watch episodes perturbed mid-episode.

``torchrl-ood demo`` (defaults: HalfCheetah-v5, the shipped TD3 policy) collects nominal episodes to train PEDM,
others to calibrate and others held out, fits :func:`torchrl_ood.fit_monitor` at a per-episode false-alarm budget
(default 5 %), then runs episodes of each severe scenario with the perturbation injected at a random step, and
prints per scenario: the share of episodes detected (first alarm at or after the onset), the median delay, the
held-out nominal false alarms, the share of perturbed episodes alarmed before the onset, then AUROC.

Cost: the episodes of each part (train, calibration, held out; each scenario's) run as the sub-envs of one
``SerialEnv`` (one policy call and, for the scenarios, one batched monitor per step); the monitor is the task's
paper-size PEDM (its ``pedm_kwargs``) under ``fit_monitor``, trained for at most ``--max-epochs`` (default 30,
with early stopping on held-out MSE). Each phase shows a progress bar and prints its wall time.

Everything random is seeded from ``--seed``: the torch generator, the nominal env, PEDM's fit and noise bank, and
each scenario's env (its injection steps and noise), so the same command on the same machine prints the same
rows (timings aside). ``--record FILE`` also writes what was printed, with the command, machine, date, config,
seeds and the SHA-256 of the policy, as a docs data file (``docs/data/quickstart-demo.json`` feeds the
quickstart page through ``torchrl-ood docs-pages``).

Example:
    $ torchrl-ood demo --task halfcheetah --episodes 20 --test-episodes 5
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import platform
import shlex
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import gymnasium
import tensordict
import torch
import torchrl
from tqdm.auto import tqdm

from torchrl_ood.detectors.episode_calibration import required_episodes
from torchrl_ood.envs import SCENARIOS, TASKS, list_scenarios, make_env
from torchrl_ood.evaluation import collect_episodes_batched, detection_metrics, monitored_episodes_batched
from torchrl_ood.metrics import wilson
from torchrl_ood.monitor import MIN_STANDARDISATION_EPISODES, fit_monitor
from torchrl_ood.provenance import provenance
from torchrl_ood.trainers.loader import policy_sha256, resolve_policy, shipped_tasks

DEFAULT_SCENARIOS = ("action_offset", "action_factor", "action_noise", "force", "body_mass")
#: The README's recommendation: with the minimum (24 at 5 %) the threshold is the largest of a few nominal episode
#: maxima, which one rare nominal episode moves by an order of magnitude (docs/panel.md, "calibration size").
CALIBRATION_EPISODES = 100
SCENARIO_SEED_STRIDE = 10_000  # sub-env j of scenario seed k runs with seed k * stride + j: no nominal seed reused


def _policy_sha256(task: str, policy: str) -> dict[str, str]:
    """The policy that ran, as ``{name: SHA-256 of its file}`` (``{}`` for random actions)."""
    if policy == "random" or (policy == "shipped" and task not in shipped_tasks()):
        return {}
    if policy == "shipped":
        return {task: policy_sha256(task)}
    return {Path(policy).stem: policy_sha256(path=policy)}


def machine_description() -> str:
    """The CPU model, its core count, the torch thread count and the GPU, e.g. for a result file's ``machine``."""
    cpuinfo = Path("/proc/cpuinfo")
    models = [line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines()
              if line.startswith("model name")] if cpuinfo.is_file() else []
    gpu = torch.cuda.get_device_name() if torch.cuda.is_available() else "no GPU"
    return (f"{models[0] if models else platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
            f"{torch.get_num_threads()} torch thread(s), {gpu}")


#: what each column of the demo's table means, for the columns a recorded run printed (this demo's and earlier ones)
COLUMN_MEANINGS = {
    "episodes": "perturbed episodes of the row: the shares `detected` and `alarmed before onset` rest on them",
    "detected": "share of perturbed episodes whose first alarm comes at or after the onset",
    "median delay": "steps from the onset to the first alarm, over detected episodes (`nan`: none detected)",
    "held-out false alarms": "share of the held-out nominal episodes with any alarm (the budget is "
                             "`--false-alarm-rate`)",
    "alarmed before onset": "share of perturbed episodes alarmed before the fault started: false alarms too",
    "AUROC": "how well the scores rank perturbed steps above the steps before the onset (0.5 = chance)",
    "AP": "average precision of the same ranking",
    "flags before": "share of the steps before the onset that were flagged (false flags)",
    "flags after": "share of the steps from the onset on that were flagged",
    "return": "mean episode return under the perturbation",
}


def render_record(data: dict) -> str:
    """The docs block of a ``--record`` file: where and when it ran, what it printed, and what its columns mean.

    A record whose table has other columns than :func:`format_table` prints now comes from an earlier demo; the
    block then says so, and names the command that refreshes it.

    Example:
        >>> record = dict(command="torchrl-ood demo", date="d", machine="m", versions={"torch": "2"}, policies={},
        ...               output=["scenario | AUROC", "--- | ---", "force | 0.5"])
        >>> print(render_record(record).splitlines()[0])
        This record comes from an earlier version of the demo, which printed the columns `scenario | AUROC`; ...
    """
    policies = "; ".join(f"policy `{name}` SHA-256 `{sha[:12]}…`" for name, sha in data["policies"].items())
    header = next((line for line in data["output"] if line.startswith("scenario |")), "")
    columns = [c.strip() for c in header.split("|")[1:] if c.strip() in COLUMN_MEANINGS]
    glossary = ["", "", "The columns of this recorded output:", "", "| column | meaning |", "|---|---|",
                *(f"| {c} | {COLUMN_MEANINGS[c]} |" for c in columns)] if columns else []
    current = format_table([]).splitlines()[0]
    outdated = (f"This record comes from an earlier version of the demo, which printed the columns `{header}`; "
                f"the demo prints `{current}` now. Rerun its command with `--record` and `torchrl-ood docs-pages` "
                "to refresh it.\n\n") if header and header != current else ""
    return (f"{outdated}What `{data['command']}` printed on {data['date']} ({data['machine']}; torch "
            f"{data['versions']['torch']}; {policies or 'random actions'}):\n\n```text\n"
            + "\n".join(data["output"]) + "\n```" + "\n".join(glossary))


def run_demo(task: str = "halfcheetah", episodes: int = 20, test_episodes: int = 5, scenarios=DEFAULT_SCENARIOS,
             severity: str = "severe", false_alarm_rate: float = 0.05, policy: str = "shipped", seed: int = 0,
             max_epochs: int = 30, out: str | None = None, record: str | None = None,
             command: str | None = None, calibration_episodes: int = CALIBRATION_EPISODES) -> list[dict]:
    """Run the demo and return one row of metrics per scenario (see the module docstring).

    ``episodes`` nominal episodes train PEDM, ``episodes`` more are held out for the false alarms, and
    ``calibration_episodes`` (at least what the budget needs) calibrate: ``fit_monitor``'s threshold and
    standardisation parts.

    ``record``: also write the printed output and the run's provenance there (``command`` is what the record
    says was run; default: the ``torchrl-ood demo`` command line of these arguments).
    """
    printed: list[str] = []

    def say(text: str) -> None:
        print(text)
        printed.extend(text.splitlines())

    torch.manual_seed(seed)
    actor, policy_name = resolve_policy(task, policy)
    started = time.perf_counter()
    needed = required_episodes(false_alarm_rate) + MIN_STANDARDISATION_EPISODES
    if calibration_episodes < needed:
        raise ValueError(f"a {false_alarm_rate:.0%} budget needs at least {needed} calibration episodes, got "
                         f"{calibration_episodes}")
    nominal_seeds = {"train": seed, "calibration": seed + 1000, "held_out": seed + 2000}
    with _phase("collect nominal episodes", say, total=3, unit="part") as bar:
        nominal = {}
        for part, n in (("train", episodes), ("calibration", calibration_episodes), ("held_out", episodes)):
            first = nominal_seeds[part]
            nominal[part] = collect_episodes_batched(task, list(range(first, first + n)), actor)
            bar.update()
    train, calibration, held_out = nominal["train"], nominal["calibration"], nominal["held_out"]
    say(f"{task}: {policy_name}; nominal episodes: {episodes} train, {calibration_episodes} calibrate, "
        f"{episodes} held out; return {train['next', 'reward'].sum().item() / episodes:.1f} per episode")
    with _phase("fit the monitor", say, total=None, unit="", disable=True):  # PEDM's own bar shows its epochs
        monitor = fit_monitor(train, calibration, false_alarm_rate, task=task, seed=seed, max_epochs=max_epochs,
                              progress=True)
        false_alarms = monitor.false_alarm_rate(held_out)
    say(f"monitor fitted in {time.perf_counter() - started:.0f} s; budget {false_alarm_rate:.0%} of nominal "
        f"episodes; held-out nominal episodes alarmed: {share_with_interval(false_alarms, episodes)} of "
        f"{episodes} (in brackets, here and below: the 95 % Wilson interval of the share)")
    rows, scenario_seeds = [], {}
    with _phase("monitor perturbed episodes", say, total=len(scenarios), unit="scenario") as bar:
        for i, scenario in enumerate(scenarios):
            scenario_seeds[scenario] = seed + 1 + i
            env_seeds = [SCENARIO_SEED_STRIDE * (seed + 1 + i) + j for j in range(test_episodes)]
            runs = monitored_episodes_batched(task, scenario, severity, monitor, actor, env_seeds)
            rows.append({"scenario": scenario, "severity": severity, "nominal_false_alarms": false_alarms,
                         "held_out_episodes": episodes, "episodes": test_episodes, **detection_metrics(runs)})
            bar.update()
    say(format_table(rows))
    say(f"total wall time {time.perf_counter() - started:.0f} s")
    config = dict(task=task, episodes=episodes, calibration_episodes=calibration_episodes,
                  test_episodes=test_episodes, scenarios=list(scenarios),
                  severity=severity, false_alarm_rate=false_alarm_rate, policy=policy, seed=seed,
                  max_epochs=max_epochs)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps({"config": config, "rows": rows}, indent=2))
    if record:
        command = command or shlex.join(
            ["torchrl-ood", "demo", "--task", task, "--episodes", str(episodes), "--calibration-episodes",
             str(calibration_episodes), "--test-episodes",
             str(test_episodes), "--scenarios", *scenarios, "--severity", severity, "--false-alarm-rate",
             str(false_alarm_rate), "--policy",
             policy, "--max-epochs", str(max_epochs), "--seed", str(seed), "--threads",
             str(torch.get_num_threads())])
        data = {"command": command, "machine": machine_description(),
                "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "config": config,
                "seeds": {"torch": seed, "nominal_envs": nominal_seeds, "pedm": seed,
                          "scenario_envs": scenario_seeds},
                "policies": _policy_sha256(task, policy),
                "versions": {m.__name__: m.__version__ for m in (torch, torchrl, tensordict, gymnasium)},
                "provenance": provenance(),
                "renderer": "torchrl_ood.apps.demo:render_record", "output": printed, "rows": rows}
        Path(record).parent.mkdir(parents=True, exist_ok=True)
        Path(record).write_text(json.dumps(data, indent=1) + "\n")
    return rows


@contextlib.contextmanager
def _phase(name: str, say, **bar):
    """A tqdm bar for the phase ``name`` (``bar``: its options), then its wall time printed (a line with
    "wall time", which the determinism test leaves out)."""
    start = time.perf_counter()
    with tqdm(desc=name, leave=False, **bar) as progress:
        yield progress
    say(f"wall time of '{name}': {time.perf_counter() - start:.0f} s")


def share_with_interval(share: float, n: int) -> str:
    """A share of ``n`` episodes with its 95 % Wilson interval.

    Example:
        >>> share_with_interval(0.1, 10)
        '10% (2%-40%)'
    """
    lo, hi = wilson(round(share * n), n)
    return f"{share:.0%} ({lo:.0%}-{hi:.0%})"


def format_table(rows: list[dict]) -> str:
    """The demo's table: each episode share with its 95 % Wilson interval, and the episodes it rests on."""
    cols = [("scenario", lambda r: r["scenario"]),
            ("episodes", lambda r: str(r["episodes"])),
            ("detected", lambda r: share_with_interval(r["detected_share"], r["episodes"])),
            ("median delay", lambda r: f"{r['median_delay']:.0f}"),
            ("held-out false alarms", lambda r: share_with_interval(r["nominal_false_alarms"], r["held_out_episodes"])),
            ("alarmed before onset", lambda r: share_with_interval(r["false_alarm_episodes"], r["episodes"])),
            ("AUROC", lambda r: f"{r['auroc']:.3f}"), ("return", lambda r: f"{r['return']:.0f}")]
    lines = [" | ".join(h for h, _ in cols), " | ".join("---" for _ in cols)]
    lines += [" | ".join(cell(row) for _, cell in cols) for row in rows]
    return "\n".join(lines)


def _cli(parser: argparse.ArgumentParser, args) -> int:
    available = {s.scenario for s in list_scenarios(args.task, severity=args.severity)}
    missing = [s for s in args.scenarios if s not in available]
    if missing:
        parser.error(f"task {args.task!r} has no {args.severity} scenario {', '.join(missing)}; "
                     f"it has: {', '.join(sorted(available))}")
    torch.set_num_threads(args.threads)
    run_demo(args.task, args.episodes, args.test_episodes, args.scenarios, args.severity, args.false_alarm_rate,
             args.policy,
             args.seed, args.max_epochs, args.out, args.record, shlex.join(["torchrl-ood", *sys.argv[1:]]),
             args.calibration_episodes)
    return 0


def _at_least(minimum: int):
    def parse(text: str) -> int:
        value = int(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    parse.__name__ = "integer"  # argparse names the type in its error: "invalid integer value"
    return parse


def _rate(text: str) -> float:
    """argparse type: a probability strictly between 0 and 1."""
    value = float(text)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must be between 0 and 1 (exclusive), got {text}")
    return value


def register_cli(subparsers) -> None:
    """Add ``demo`` (options with help, defaults and choices; bad values are argparse errors, exit status 2)."""
    p = subparsers.add_parser("demo", help="fit PEDM on nominal episodes and monitor perturbed ones",
                              description="Fit PEDM on nominal episodes of a task and monitor perturbed ones.",
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--task", default="halfcheetah", choices=list(TASKS), metavar="TASK",
                   help=f"task of the suite: {', '.join(TASKS)}")
    p.add_argument("--episodes", type=_at_least(3), default=20,
                   help="nominal episodes to train on, and as many held out to measure false alarms (at least 3); "
                        "the calibration episodes come on top (--calibration-episodes)")
    p.add_argument("--calibration-episodes", type=_at_least(1), default=CALIBRATION_EPISODES,
                   help="nominal episodes that standardise and calibrate the monitor (at least what the budget "
                        "needs: 24 at 5 %%); fewer than 100 leave the threshold at the mercy of a rare nominal "
                        "episode (docs/panel.md)")
    p.add_argument("--test-episodes", type=_at_least(1), default=5, help="perturbed episodes per scenario")
    names = sorted({key[1] for key in SCENARIOS})
    p.add_argument("--scenarios", nargs="+", default=list(DEFAULT_SCENARIOS), choices=names, metavar="SCENARIO",
                   help=f"perturbation scenarios: {', '.join(names)} (the task must have them)")
    p.add_argument("--severity", default="severe", choices=["minor", "severe"], help="scenario severity")
    p.add_argument("--false-alarm-rate", type=_rate, default=0.05, help="per-episode budget on nominal episodes, in (0, 1)")
    p.add_argument("--policy", default="shipped",
                   help="'shipped' (the task's TD3 actor), 'random' (uniform actions), or the path of a .safetensors "
                        "actor file written by 'torchrl-ood train-policy' (its best_actor.safetensors)")
    p.add_argument("--max-epochs", type=_at_least(1), default=30,
                   help="PEDM training epochs at most (the task's paper network; 30 keeps the demo within minutes)")
    p.add_argument("--seed", type=int, default=0, help="seeds the envs, the injection draws and PEDM")
    p.add_argument("--threads", type=_at_least(1), default=1, help="torch threads (the recorded runs used 1)")
    p.add_argument("--out", default=None, help="write the config and rows as JSON here")
    p.add_argument("--record", default=None, help="write the printed output with the command, machine, date, "
                                                  "config, seeds and policy SHA-256 here (a docs data file)")
    p.set_defaults(func=functools.partial(_cli, p))
