"""``torchrl-ood bench-dexter``: DEXTER, DEXTER+C, the episode baseline and the package's detectors on DEXTER's
time-correlated-noise scenarios and on the paper's severe scenarios, at a 5 % per-episode false-alarm budget.

For every task and *group* (an AR-noise mode and strength, or ``clean`` for the paper's scenarios) the run collects
with the task's shipped policy: ``fit`` nominal episodes (the detectors' training data), ``std`` nominal episodes
(the reference mean / spread of the CUSUM detectors), ``cal`` nominal episodes (every threshold), and the test
conditions (lag-1 / lag-2 AR noise; the five severe semantic scenarios), onsets drawn uniformly in
[5, horizon - 5). In an AR group the nominal episodes carry white noise of the group's strength (DEXTER's
protocol: detectors train on uncorrelated noise of the same strength). Every detector's threshold is the one that
at most 5 % of the ``cal`` episodes ever exceed (the conformal rank of the per-episode maxima; with 20 episodes, their
maximum). Per (condition, detector) a row records AUROC over all steps (ours, and DEXTER's way, max(AUROC,
1 - AUROC)), the share of perturbed episodes detected at or after the onset, the median delay, the share of test
episodes with a false alarm before the onset, and the detector's mean per-step cost online: its step scorer (what
``OODTransform`` runs each step), one sub-env, one thread, thread CPU time over one ``cal`` episode, so that other
processes' preemption does not count. ``--recost`` measures the costs again from the cache (on a quieter
machine, say) and leaves every other figure as it is.

Episodes, fitted detectors, DEXTER's features and the rows are cached under the output directory, so an
interrupted run resumes; ``--export`` writes the committed data file (``docs/data/dexter.json``) that
:func:`render` turns into the results section of docs/dexter.md.

Example:
    >>> spec = group_spec("reacher", "arno-light")
    >>> spec["conditions"]
    ['arno-lag1-light', 'arno-lag2-light']
"""
from __future__ import annotations

import argparse
import copy
import datetime
import json
import math
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import TransformedEnv

from torchrl_ood import metrics
from torchrl_ood.benchmark.store import EPISODES_KIND
from torchrl_ood.checkpoint import load_state, save_state
from torchrl_ood.detectors.base import OODDetector
from torchrl_ood.detectors.classical import KNNDetector
from torchrl_ood.detectors.dexter import DEXTER, DEXTERCusum
from torchrl_ood.detectors.episode_mean_rbf import EpisodeMeanRBF
from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.detectors.sequential import SequentialDetector
from torchrl_ood.envs import get_ar_scenario, get_task, make_env
from torchrl_ood.evaluation import collect_episodes
from torchrl_ood.monitor import fit_monitor
from torchrl_ood.provenance import HostSteal, provenance
from torchrl_ood.trainers.loader import load_policy, policy_sha256
from torchrl_ood.transforms import InjectionSchedule

SEVERE = ("body_mass", "action_factor", "action_offset", "action_noise", "force")
DETECTORS = ("monitor", "PEDM", "PEDM+CUSUM", "KNN+", "DEXTER", "DEXTER+C", "EpisodeMeanRBF")
FALSE_ALARM = 0.05
_NEVER = 10**9  # an onset beyond every horizon: the nominal episodes of an AR group carry white noise only


def group_spec(task: str, group: str) -> dict:
    """The conditions of a group: ``"clean"`` (the paper's severe scenarios) or ``"MODE-STRENGTH"``."""
    if group == "clean":
        return {"conditions": [f"{s}-severe" for s in SEVERE]}
    mode, strength = group.split("-")
    return {"conditions": [get_ar_scenario(task, mode, lag, strength).name for lag in ("lag1", "lag2")]}


def _env(task: str, group: str, condition: str | None, seed: int):
    """The env of a nominal (``condition=None``) or test episode batch of ``group``."""
    horizon = get_task(task).horizon
    onsets = InjectionSchedule(low=5, horizon=horizon - 5, seed=seed)
    if group == "clean":
        if condition is None:
            return make_env(task, seed=seed)
        return make_env(task, condition.rsplit("-", 1)[0], "severe", seed=seed, injection=onsets)
    mode, strength = group.split("-")
    lag = "lag1" if condition is None else condition.split("-")[1]
    scenario = get_ar_scenario(task, mode, lag, strength)
    schedule = InjectionSchedule(step=_NEVER) if condition is None else onsets
    return TransformedEnv(make_env(task, seed=seed), scenario.build(schedule, seed=seed), auto_unwrap=False)


class _Run:
    """Cached episodes, models and rows of one output directory."""

    def __init__(self, root: Path, config: dict):
        self.root, self.config = Path(root), config
        self.root.mkdir(parents=True, exist_ok=True)

    def episodes(self, task: str, group: str, name: str, condition: str | None, n: int, seed: int) -> TensorDictBase:
        """The ``n`` episodes of ``condition``, collected once and stored in the package's one file format
        (:func:`~torchrl_ood.checkpoint.save_state`: safetensors, checksummed, atomic; never a pickle)."""
        path = self.root / "episodes" / task / group / f"{name}.safetensors"
        if path.is_file():
            payload = load_state(path, kind=EPISODES_KIND)
            return TensorDict(payload["data"], batch_size=payload["batch"])
        env = _env(task, group, condition, seed)
        with torch.no_grad():
            data = collect_episodes(env, load_policy(task, env=env), n, get_task(task).horizon)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_state(path, {"data": data.to_dict(), "batch": list(data.batch_size)}, kind=EPISODES_KIND)
        return data

    def model(self, task: str, group: str, name: str, build) -> OODDetector:
        path = self.root / "models" / task / group / f"{name}.safetensors"
        if path.is_file():
            return OODDetector.load(path)
        detector = build()
        path.parent.mkdir(parents=True, exist_ok=True)
        detector.save(path)
        return detector


def _detectors(run: _Run, task: str, group: str, fit: TensorDictBase, std: TensorDictBase,
               cal: TensorDictBase) -> dict:
    seed, cache = run.config["seed"], str(run.root / "features")
    pedm_kwargs = {**get_task(task).pedm_kwargs(), "seed": seed, "progress": False, **run.config["pedm"]}
    pedm = run.model(task, group, "PEDM", lambda: PEDM.fit(fit, **pedm_kwargs))
    dexter = run.model(task, group, "DEXTER", lambda: DEXTER.fit(fit, features=run.config["features"],
                                                                   feature_cache=cache))
    return {
        "monitor": run.model(task, group, "monitor", lambda: fit_monitor(None, _concat(std, cal), FALSE_ALARM,
                                                                         base=pedm, seed=seed)),
        "PEDM": pedm,
        "PEDM+CUSUM": run.model(task, group, "PEDM+CUSUM",
                                lambda: SequentialDetector(copy.deepcopy(pedm), "cusum", drift=0.5).fit(std)),
        "KNN+": run.model(task, group, "KNN+", lambda: KNNDetector.fit(fit, n_neighbors=1, features="transition")),
        "DEXTER": dexter,
        "DEXTER+C": run.model(task, group, "DEXTER+C", lambda: DEXTERCusum(copy.deepcopy(dexter)).fit(std)),
        "EpisodeMeanRBF": run.model(task, group, "EpisodeMeanRBF", lambda: EpisodeMeanRBF.fit(fit, seed=seed)),
    }


def _concat(first: TensorDictBase, second: TensorDictBase) -> TensorDictBase:
    """Two episode batches as one, the second's episode ids shifted past the first's."""
    second = second.clone()
    second["collector", "traj_ids"] += int(first["collector", "traj_ids"].max()) + 1
    return torch.cat([first, second])


def _per_episode(data: TensorDictBase, values: torch.Tensor) -> list[torch.Tensor]:
    _, counts = torch.unique_consecutive(data["collector", "traj_ids"], return_counts=True)
    return list(values.reshape(-1).split(counts.tolist()))


def episode_threshold(maxima: torch.Tensor, rate: float = FALSE_ALARM) -> float:
    """The smallest threshold that at most ``rate`` of new nominal episodes exceed (conformal rank of the maxima).

    Example:
        >>> episode_threshold(torch.arange(20.0))  # 20 episodes, 5 %: their maximum
        19.0
    """
    n = maxima.numel()
    rank = min(n, math.ceil((n + 1) * (1 - rate)))
    return float(torch.sort(maxima.double()).values[rank - 1])


def step_cost_ms(detector: OODDetector, episode: TensorDictBase) -> float:
    """Mean thread-CPU ms per step of the detector's default step scorer (``OODTransform``'s per-step call) over
    ``episode``, one env, state carried as online; after one warm-up step (a compiled kernel loads on its first
    call)."""
    step = detector.step_scorer(torch.Size([]))
    obs, act, nxt = (episode[key].float() for key in ("observation", "action", ("next", "observation")))
    step(obs[0], act[0], nxt[0], detector.init_state(torch.Size([])))
    state = detector.init_state(torch.Size([]))
    started = time.thread_time()
    for t in range(len(obs)):
        _, state = step(obs[t], act[t], nxt[t], state)
    return 1e3 * (time.thread_time() - started) / len(obs)


def _counts(run: _Run, task: str) -> dict[str, int]:
    """Episodes per part (fit, std, cal, test) for ``task``."""
    return dict(zip(("fit", "std", "cal", "test"), run.config["episodes"].get(task, run.config["episodes"]["default"])))


def _nominal(run: _Run, task: str, group: str) -> tuple[TensorDictBase, TensorDictBase, TensorDictBase]:
    """The group's nominal episodes (fit, std, cal), from the cache or collected from their seeds."""
    n, seed = _counts(run, task), run.config["seed"]
    return tuple(run.episodes(task, group, part, None, n[part], seed + i)
                 for i, part in enumerate(("fit", "std", "cal")))


def _costs(detectors: dict, cal: TensorDictBase) -> dict[str, float]:
    """Each detector's :func:`step_cost_ms` on the first ``cal`` episode."""
    first = cal[cal["collector", "traj_ids"] == cal["collector", "traj_ids"][0]]
    return {name: step_cost_ms(d, first) for name, d in detectors.items()}


def recost_group(run: _Run, task: str, group: str) -> list[dict]:
    """The cached rows of one (task, group) with every detector's ``cost_ms`` measured again on the same ``cal``
    episode (the detectors from the cache; nothing else changes)."""
    out_path = run.root / "rows" / task / f"{group}.json"
    rows = json.loads(out_path.read_text())
    fit, std, cal = _nominal(run, task, group)
    costs = _costs(_detectors(run, task, group, fit, std, cal), cal)
    rows = [{**row, "cost_ms": costs[row["detector"]]} for row in rows]
    out_path.write_text(json.dumps(rows))
    return rows


def _row(scores: list, labels: list, threshold: float) -> dict:
    pooled_s, pooled_y = torch.cat(scores), torch.cat(labels).bool()
    onsets = [int(y.nonzero()[0]) if y.any() else None for y in labels]
    auroc = metrics.auroc(pooled_s, pooled_y) if pooled_y.any() and not pooled_y.all() else float("nan")
    stats = metrics.episode_alarm_stats([s > threshold for s in scores], onsets)
    row = {"auroc": auroc, "auroc_dexter": max(auroc, 1 - auroc), "detected": stats["detected_share"],
           "median_delay": stats["median_delay"], "false_alarm": stats["false_alarm_episodes"],
           "episodes": len(scores), "perturbed": sum(o is not None for o in onsets)}
    return _no_nan(row)


def _no_nan(row: dict) -> dict:
    return {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in row.items()}  # JSON has no NaN


def run_group(run: _Run, task: str, group: str) -> list[dict]:
    """Rows of one (task, group), cached; detectors missing from the cached rows are added."""
    out_path = run.root / "rows" / task / f"{group}.json"
    rows = json.loads(out_path.read_text()) if out_path.is_file() else []
    missing = [d for d in DETECTORS if d not in {r["detector"] for r in rows}]
    if not missing:
        return rows
    n, seed = _counts(run, task), run.config["seed"]
    fit, std, cal = _nominal(run, task, group)
    detectors = {k: v for k, v in _detectors(run, task, group, fit, std, cal).items() if k in missing}
    # the monitor calibrates itself (on a split of std + cal it makes inside fit_monitor); the others on cal
    thresholds = {name: d.threshold_ if name == "monitor" else
                  episode_threshold(torch.stack([s.max() for s in _per_episode(cal, d.score(cal))]))
                  for name, d in detectors.items()}
    costs = _costs(detectors, cal)
    for i, condition in enumerate(group_spec(task, group)["conditions"]):
        test = run.episodes(task, group, condition, condition, n["test"], seed + 10 + i)
        labels = _per_episode(test, test["next", "ood_label"].float())
        for name, detector in detectors.items():
            row = _row(_per_episode(test, detector.score(test)), labels, thresholds[name])
            rows.append({"task": task, "group": group, "condition": condition, "detector": name,
                         "cost_ms": costs[name], **row})
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(rows))
    return rows


def tsfresh_check(run: _Run, task: str, group: str, k: int) -> list[dict]:
    """DEXTER with tsfresh features against the catch22 variant on a fixed subsample: both fitted on the first ``k``
    ``fit`` episodes, scored on the first ``k`` episodes of each test condition (AUROC only: ``k`` calibration
    episodes cannot set a 5 % threshold), and the per-step cost of each on one ``cal`` episode."""
    out_path = run.root / "rows" / task / f"{group}.tsfresh-{k}.json"
    if out_path.is_file():
        return json.loads(out_path.read_text())
    n, seed = _counts(run, task), run.config["seed"]

    def first(data: TensorDictBase, count: int) -> TensorDictBase:
        ids = data["collector", "traj_ids"]
        return data[ids < ids.unique()[count - 1] + 1]

    fit = first(run.episodes(task, group, "fit", None, n["fit"], seed), k)
    cal = run.episodes(task, group, "cal", None, n["cal"], seed + 2)
    one = cal[cal["collector", "traj_ids"] == cal["collector", "traj_ids"][0]]
    rows = []
    for features in ("tsfresh", "catch22"):
        started = time.perf_counter()
        detector = run.model(task, group, f"DEXTER-{features}-{k}", lambda: DEXTER.fit(
            fit, features=features, feature_cache=str(run.root / "features")))
        fit_s = time.perf_counter() - started
        cost = step_cost_ms(detector, one)
        for i, condition in enumerate(group_spec(task, group)["conditions"]):
            test = first(run.episodes(task, group, condition, condition, n["test"], seed + 10 + i), k)
            labels = torch.cat(_per_episode(test, test["next", "ood_label"].float())).bool()
            auroc = metrics.auroc(detector.score(test).flatten(), labels)
            rows.append({"task": task, "group": group, "condition": condition, "features": features, "episodes": k,
                         "auroc": auroc, "auroc_dexter": max(auroc, 1 - auroc), "cost_ms": cost,
                         "fit_s": fit_s})
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(rows))
    return rows


# ------------------------------------------------------------------------------------------------- the page
def _fmt(value, digits=2) -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def render(data: dict) -> str:
    """Markdown tables of a ``bench-dexter --export`` data file: one table per task and group."""
    rows = data["rows"]
    present = {r["detector"] for r in rows}
    detectors = [d for d in DETECTORS if d in present] + sorted(present - set(DETECTORS))
    lines = [f"Run: `{data['command']}` on {data['machine']}, {data['date']}. Seeds {data['seeds']}. "
             f"Episodes per task (fit / std / cal / test): "
             + "; ".join(f"{t} {' / '.join(map(str, e))}" for t, e in data["config"]["episodes"].items())
             + f". DEXTER features: {data['config']['features']}; PEDM: {data['config']['pedm']}.", ""]
    for task, group in dict.fromkeys((r["task"], r["group"]) for r in rows):
        sub = [r for r in rows if r["task"] == task and r["group"] == group]
        lines += [f"**{task}, {group}** — AUROC (DEXTER's max(AUROC, 1 − AUROC)) / detected share / median delay "
                  "(steps) at 5 % per-episode false alarms on held-out nominal episodes", "",
                  "| condition | " + " | ".join(detectors) + " |", "|---" * (len(detectors) + 1) + "|"]
        for condition in dict.fromkeys(r["condition"] for r in sub):
            cells = {r["detector"]: r for r in sub if r["condition"] == condition}
            lines.append(f"| {condition} | " + " | ".join(
                f"{_fmt(c['auroc'])} ({_fmt(c['auroc_dexter'])}) / {_fmt(c['detected'])} / {_fmt(c['median_delay'], 0)}"
                if (c := cells.get(d)) else "–" for d in detectors) + " |")
        per_detector = {d: [r for r in sub if r["detector"] == d] for d in detectors}
        lines.append("| false alarms before onset (test) | " + " | ".join(
            _fmt(sum(r["false_alarm"] for r in rs) / len(rs)) if rs else "–" for rs in per_detector.values()) + " |")
        lines.append("| cost per step (ms) | " + " | ".join(
            _fmt(rs[0]["cost_ms"], 3) if rs else "–" for rs in per_detector.values()) + " |")
        lines.append("")
    checks = data.get("tsfresh_check", [])
    if checks:
        lines += ["**DEXTER's features: tsfresh (the original) against catch22**, both fitted on the same first "
                  "episodes of each group and scored on the first episodes of each condition — AUROC (DEXTER's way) "
                  "and per-step cost", "",
                  "| task, condition | episodes | tsfresh AUROC | catch22 AUROC | tsfresh ms/step | catch22 ms/step |",
                  "|---|---|---|---|---|---|"]
        for task, condition in dict.fromkeys((r["task"], r["condition"]) for r in checks):
            pair = {r["features"]: r for r in checks if r["task"] == task and r["condition"] == condition}
            t, c = pair["tsfresh"], pair["catch22"]
            lines.append(f"| {task}, {condition} | {t['episodes']} | {_fmt(t['auroc'])} ({_fmt(t['auroc_dexter'])}) "
                         f"| {_fmt(c['auroc'])} ({_fmt(c['auroc_dexter'])}) | {_fmt(t['cost_ms'], 1)} "
                         f"| {_fmt(c['cost_ms'], 3)} |")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


# ------------------------------------------------------------------------------------------------- CLI
def _cmd(args) -> int:
    torch.set_num_threads(1)
    args.command = args.command or "torchrl-ood " + " ".join(sys.argv[1:])
    config = {"episodes": {"default": args.episodes, "halfcheetah": args.episodes_halfcheetah}, "seed": args.seed,
              "features": args.features, "pedm": {"max_epochs": args.pedm_epochs}}
    root = Path(args.out)
    stored = root / "config.json"
    if stored.is_file() and json.loads(stored.read_text()) != config:
        raise SystemExit(f"{root} holds a run with another configuration ({stored}); use another --out")
    root.mkdir(parents=True, exist_ok=True)
    stored.write_text(json.dumps(config))
    if args.recost and args.tsfresh:
        raise SystemExit("--recost re-measures the groups' rows, not the tsfresh check: give one of them")
    run = _Run(root, config)
    with HostSteal() as steal:
        _run_groups(run, args)
    if steal.share is not None:  # the per-step costs are inflated by about this share (see HostSteal)
        print(f"hypervisor steal during the run: {steal.share:.1%} of the busy CPU time", flush=True)
    if args.export:
        paths = sorted((root / "rows").glob("*/*.json"))
        rows = [_no_nan(r) for p in paths if ".tsfresh-" not in p.name for r in json.loads(p.read_text())]
        checks = [r for p in paths if ".tsfresh-" in p.name for r in json.loads(p.read_text())]
        tasks = sorted({r["task"] for r in rows})
        data = {"command": args.command, "machine": args.machine, "date": datetime.date.today().isoformat(),
                "config": config, "seeds": [args.seed], "policies": {t: policy_sha256(t) for t in tasks},
                "renderer": "torchrl_ood.apps.bench_dexter:render", "rows": rows,
                "tsfresh_check": checks, "provenance": provenance()}
        Path(args.export).write_text(json.dumps(data, indent=1) + "\n")
    return 0


def _run_groups(run: _Run, args) -> None:
    """The rows (or the tsfresh check, or the costs again) of every task and group asked for."""
    for task in args.tasks:
        for group in args.groups:
            if group != "clean" and group.split("-")[0] not in _modes(task):
                continue
            if args.recost:
                if not (run.root / "rows" / task / f"{group}.json").is_file():
                    continue
                rows = recost_group(run, task, group)
            else:
                rows = tsfresh_check(run, task, group, args.tsfresh) if args.tsfresh else run_group(run, task, group)
            print(f"{task} {group}: {len(rows)} rows", flush=True)


def _modes(task: str) -> list[str]:
    modes = []
    for mode in ("arno", "arns", "arts"):
        try:
            get_ar_scenario(task, mode, "lag1")
            modes.append(mode)
        except ValueError:
            pass
    return modes


def register_cli(subparsers) -> None:
    """Add ``torchrl-ood bench-dexter``."""
    p = subparsers.add_parser("bench-dexter", help="DEXTER and the package's detectors on AR-noise and severe scenarios",
                              description=__doc__.splitlines()[0])
    p.add_argument("--out", default="/work/runs/dexter", help="cache directory (episodes, models, features, rows)")
    p.add_argument("--tasks", nargs="*", default=["cartpole", "reacher", "halfcheetah"])
    p.add_argument("--groups", nargs="+", default=["clean", "arno-light", "arns-light"],
                   help="'clean' (the paper's severe scenarios) and AR groups MODE-STRENGTH")
    p.add_argument("--episodes", nargs=4, type=int, default=[20, 10, 20, 20], metavar=("FIT", "STD", "CAL", "TEST"))
    p.add_argument("--episodes-halfcheetah", nargs=4, type=int, default=[10, 10, 20, 10])
    p.add_argument("--features", default="catch22", choices=["catch22", "tsfresh"])
    p.add_argument("--pedm-epochs", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tsfresh", type=int, default=0, metavar="K",
                   help="instead of the groups' rows: DEXTER with tsfresh vs catch22 on the first K episodes")
    p.add_argument("--recost", action="store_true",
                   help="measure the cached rows' per-step costs again (nothing else is recomputed)")
    p.add_argument("--export", help="write the docs data file (docs/data/dexter.json)")
    p.add_argument("--machine", default="2-core shared CPU, 1 torch thread")
    p.add_argument("--command", default="", help="the command line recorded in the data file (default: this one)")
    p.set_defaults(func=_cmd)
