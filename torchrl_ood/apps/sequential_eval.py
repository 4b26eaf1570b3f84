"""Per-step vs sequential detection on one task: ``torchrl-ood sequential-eval``.

Collects nominal episodes of the task's policy (the shipped TD3 actor where there is one, else uniform random
actions) and splits them by episode into three disjoint sets: *train* (PEDM is fitted on them), *calibration*
(the sequential detectors standardise PEDM's log-scores and set their thresholds on them) and *held-out*
(the achieved false-alarm rate per nominal episode is measured on them). Every detector is calibrated to the
same ``--target`` false-alarm probability per nominal episode, except ``step-max``, PEDM with the paper's
max-validation threshold:

- ``step-max``: PEDM alone, threshold = the largest calibration score (the paper's rule);
- ``step``: PEDM alone at the target rate (``SequentialDetector(statistic="window", window=1)``);
- ``cusum k=...`` (one per ``--drifts`` value), ``ewma``, ``window``: the sequential statistics;
- ``cusum-t k=...``: CUSUM with the first allowance on log-scores standardised per step index
  (``standardise="step"``).

Then, for each scenario of the task at each severity, it runs perturbed episodes (onset drawn uniformly in
``[2, --max-onset)``) monitored online by the first CUSUM detector through ``OODTransform``, scores the same
episodes offline with the other detectors, and prints one row per (scenario, detector): pooled AUROC, share of
perturbed episodes detected after onset, median delay, share of episodes with a false alarm before onset, and
share of episodes flagged at all (the number to compare with the nominal rate for minor disturbances).

Example:
    $ torchrl-ood sequential-eval --task cartpole --threads 1
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from torchrl_ood.data import episode_ids
from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.detectors.sequential import SequentialDetector
from torchrl_ood.envs import get_task, list_scenarios, make_env
from torchrl_ood.evaluation import collect_episodes, detection_metrics, monitored_episodes
from torchrl_ood.trainers.loader import resolve_policy
from torchrl_ood.transforms.perturbations import InjectionSchedule


def build_detectors(pedm: PEDM, calibration, target: float, drifts, alpha: float, window: int) -> dict:
    """The compared detectors, each calibrated on the nominal ``calibration`` episodes (see the module docstring)."""
    detectors = {"step-max": pedm.calibrate(calibration, rule="max")}
    variants = [("step", dict(statistic="window", window=1))]
    variants += [(f"cusum k={k:g}", dict(statistic="cusum", drift=k)) for k in drifts]
    variants += [(f"cusum-t k={drifts[0]:g}", dict(statistic="cusum", drift=drifts[0], standardise="step")),
                 ("ewma", dict(statistic="ewma", alpha=alpha)), ("window", dict(statistic="window", window=window))]
    for name, kw in variants:
        detector = SequentialDetector(pedm, **kw).fit(calibration)
        detectors[name] = detector.calibrate(calibration, rule="episode_false_alarm", target=target)
    return detectors


def _with_scores(run, detector):
    """A copy of a monitored episode carrying ``detector``'s offline scores and flags."""
    run = run.clone()
    score = detector.score(run).unsqueeze(-1)
    run.set(("next", "ood_score"), score)
    run.set(("next", "ood_flag"), score > detector.threshold_)
    return run


def scenario_rows(runs, detectors: dict, online: str, scenario: str, severity: str) -> tuple[list[dict], float]:
    """One row of metrics per detector on the ``runs`` monitored by ``detectors[online]``; also the largest
    online-offline difference of that detector's statistic."""
    rows, gap = [], 0.0
    for name, detector in detectors.items():
        scored = [_with_scores(r, detector) for r in runs]
        if name == online:
            gap = max(float((a["next", "ood_score"] - b["next", "ood_score"]).abs().nan_to_num(0.0).max())
                      for a, b in zip(runs, scored))
        flagged = sum(bool(r["next", "ood_flag"].any()) for r in scored) / len(scored)
        perturbed = sum(bool(r["next", "ood_label"].any()) for r in scored)
        rows.append({"scenario": scenario, "severity": severity, "detector": name, "perturbed": perturbed,
                     "episodes": len(scored), "flagged": flagged, **detection_metrics(scored)})
    return rows, gap


def run_sequential_eval(task: str = "cartpole", train_episodes: int = 40, calibration_episodes: int = 40,
                        heldout_episodes: int = 100, test_episodes: int = 20, severities=("severe", "minor"), scenarios=None,
                        target: float = 0.05, drifts=(0.5, 2.0), alpha: float = 0.1, window: int = 10,
                        max_onset: int | None = None, policy: str = "shipped", seed: int = 0,
                        max_epochs: int = 40, out: str | None = None) -> dict:
    """Run the comparison (see the module docstring); returns the nominal rates and the scenario rows."""
    started = time.perf_counter()
    torch.manual_seed(seed)
    actor, policy_name = resolve_policy(task, policy)
    spec = get_task(task)
    max_onset = max_onset or spec.horizon
    nominal = collect_episodes(make_env(task, seed=seed), actor, train_episodes + calibration_episodes + heldout_episodes)
    ids = nominal["collector", "traj_ids"]
    train = nominal[ids < train_episodes]
    calibration = nominal[(ids >= train_episodes) & (ids < train_episodes + calibration_episodes)]
    heldout = nominal[ids >= train_episodes + calibration_episodes]
    lengths = torch.bincount(ids).float()
    print(f"{task}: {policy_name}; nominal episodes {train_episodes} train / {calibration_episodes} calibration / "
          f"{heldout_episodes} held-out, mean length {lengths.mean():.0f} steps (horizon {spec.horizon})")
    pedm = PEDM.fit(train, seed=seed, max_epochs=max_epochs, progress=False, **spec.pedm_kwargs())
    detectors = build_detectors(pedm, calibration, target, drifts, alpha, window)
    online = f"cusum k={drifts[0]:g}"
    fit_s = time.perf_counter() - started
    nominal_rates = {name: _heldout_rate(d, heldout) for name, d in detectors.items()}
    print(f"PEDM fitted and detectors calibrated in {fit_s:.0f} s; false alarms per held-out nominal episode "
          f"(target {target:.0%}): " + ", ".join(f"{k} {v:.1%}" for k, v in nominal_rates.items()))
    rows, gaps = [], []
    chosen = [s for sev in severities for s in list_scenarios(task, severity=sev)
              if scenarios is None or s.scenario in scenarios]
    for i, s in enumerate(chosen):
        injection = InjectionSchedule(low=2, horizon=max_onset, seed=seed + 1 + i)
        runs = monitored_episodes(task, s.scenario, s.severity, detectors[online], actor, test_episodes,
                                  seed=seed + 1 + i, injection=injection)
        scenario_result, gap = scenario_rows(runs, detectors, online, s.scenario, s.severity)
        rows += scenario_result
        gaps.append(gap)
    wall = time.perf_counter() - started
    print(format_table(rows))
    print(f"online ({online}, OODTransform) vs offline statistic: max |difference| {max(gaps):.2g}")
    print(f"total wall time {wall:.0f} s")
    result = {"config": dict(task=task, policy=policy_name, train_episodes=train_episodes,
                             calibration_episodes=calibration_episodes, heldout_episodes=heldout_episodes,
                             test_episodes=test_episodes, severities=list(severities),
                             scenarios=sorted({s.scenario for s in chosen}), target=target, drifts=list(drifts),
                             alpha=alpha, window=window, max_onset=max_onset, seed=seed, max_epochs=max_epochs,
                             threads=torch.get_num_threads()),
              "nominal_false_alarm_rate": nominal_rates, "rows": rows, "online_offline_gap": max(gaps),
              "wall_s": wall}
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(result, indent=2))
    return result


def _heldout_rate(detector, heldout) -> float:
    """Share of held-out nominal episodes with at least one flag."""
    episode = torch.unique(episode_ids(heldout), return_inverse=True)[1]
    flags = detector.predict(heldout).float()
    return float(torch.zeros(int(episode.max()) + 1).index_add_(0, episode, flags).gt(0).float().mean())


def format_table(rows: list[dict]) -> str:
    """Markdown table: one row per (scenario, severity, detector)."""
    cols = [("severity", "severity", "{}"), ("scenario", "scenario", "{}"), ("detector", "detector", "{}"),
            ("auroc", "AUROC", "{:.3f}"), ("perturbed", "perturbed eps", "{}"), ("detected_share", "detected", "{:.0%}"),
            ("median_delay", "median delay", "{:.0f}"), ("false_alarm_episodes", "false alarm eps", "{:.0%}"),
            ("flagged", "flagged eps", "{:.0%}"), ("flag_rate_after", "flags after onset", "{:.0%}")]
    lines = ["| " + " | ".join(h for _, h, _ in cols) + " |", "|" + "---|" * len(cols)]
    for row in rows:
        lines.append("| " + " | ".join(fmt.format(row[k]) for k, _, fmt in cols) + " |")
    return "\n".join(lines)


def _cli(args) -> int:
    torch.set_num_threads(args.threads)
    run_sequential_eval(args.task, args.train_episodes, args.calibration_episodes, args.heldout_episodes,
                        args.test_episodes, args.severities, args.scenarios, args.target, args.drifts, args.alpha, args.window,
                        args.max_onset, args.policy, args.seed, args.max_epochs, args.out)
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser("sequential-eval", help="per-step PEDM vs CUSUM / EWMA / window detection on a task",
                              description=__doc__.splitlines()[0])
    p.add_argument("--task", default="cartpole")
    p.add_argument("--train-episodes", type=int, default=40, help="nominal episodes PEDM is fitted on")
    p.add_argument("--calibration-episodes", type=int, default=40, help="nominal episodes for mu/sigma and thresholds")
    p.add_argument("--heldout-episodes", type=int, default=100, help="nominal episodes for the achieved rate")
    p.add_argument("--test-episodes", type=int, default=20, help="perturbed episodes per scenario and severity")
    p.add_argument("--severities", nargs="+", default=["severe", "minor"], choices=["severe", "minor"])
    p.add_argument("--scenarios", nargs="+", default=None, help="only these scenarios (default: all of the task)")
    p.add_argument("--target", type=float, default=0.05, help="false-alarm probability per nominal episode")
    p.add_argument("--drifts", type=float, nargs="+", default=[0.5, 2.0],
                   help="CUSUM allowances k, one detector each (the first one monitors online)")
    p.add_argument("--alpha", type=float, default=0.1, help="EWMA weight")
    p.add_argument("--window", type=int, default=10, help="sliding-window length")
    p.add_argument("--max-onset", type=int, default=None, help="onsets drawn in [2, max-onset) (default: horizon)")
    p.add_argument("--policy", default="shipped", help="'shipped', 'random' or a policy file")
    p.add_argument("--max-epochs", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="write the config, nominal rates and rows as JSON here")
    p.set_defaults(func=_cli)
