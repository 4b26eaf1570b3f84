"""The benchmark's two kinds of independent jobs, each a plain function of (config, run directory, task, key).

- :func:`collect_job` collects one condition's episodes (see :mod:`torchrl_ood.benchmark.episodes`).
- :func:`fit_score_job` fits the detectors of one ``fit_key`` on a task's nominal episodes (or loads the stored
  fit), calibrates the thresholds on the held-out nominal episodes, and scores every stored condition offline,
  writing one result cell per (condition, detector). Cells already in the store are skipped; a job whose cells all
  exist fits nothing. Sequence detectors (``detector.sequential``) score each episode on its own, in time order.
  A calibrated alarm (``spec.calibrated``: ``monitor``, ``PEDM per-step``, ``PEDM + CUSUM``) is built from the
  fitted PEDM and the ``"nominal-cal"`` episodes, split into standardisation / threshold halves by
  :func:`~torchrl_ood.monitor.split_calibration`; its cells (``"kind": "alarm"``) hold the alarm measurement at
  ``config.false_alarm_rate`` per episode: the held-out false alarms of the ``"nominal"`` episodes
  (:func:`~torchrl_ood.evaluation.false_alarm_row`) and per perturbed cell the detected share, median delay,
  pre-onset alarms and AUROC (:func:`~torchrl_ood.evaluation.cell_row`).

Jobs take the config as JSON, so they pickle cheaply to pool workers and Ray tasks, and save it in every cell.

Example:
    >>> import tempfile
    >>> from torchrl_ood.benchmark.config import BenchmarkConfig
    >>> cfg = BenchmarkConfig(tasks=["cartpole"], scenarios=["force"], severities=["severe"], episodes=2,
    ...                       nominal_episodes=3, policy="random", detectors=["PEDM"],
    ...                       pedm={"hidden": [16], "max_epochs": 1, "particles": 8})
    >>> root = tempfile.mkdtemp()
    >>> for condition in ("nominal-fit", "nominal", "force-severe"):
    ...     _ = collect_job(cfg.to_json(), root, "cartpole", condition)
    >>> fit_score_job(cfg.to_json(), root, "cartpole", "PEDM")["computed"]
    2
    >>> fit_score_job(cfg.to_json(), root, "cartpole", "PEDM")["computed"]
    0
"""
from __future__ import annotations

import json
import time

import torch
from tensordict import TensorDictBase

from torchrl_ood.benchmark.cell_metrics import nominal_cell_metrics, perturbed_cell_metrics
from torchrl_ood.benchmark.config import BenchmarkConfig
from torchrl_ood.benchmark.episodes import NOMINAL_CAL, NOMINAL_FIT, NOMINAL_TEST, collect_condition
from torchrl_ood.benchmark.export import episode_lengths
from torchrl_ood.benchmark.panel_detectors import DetectorInputs
from torchrl_ood.benchmark.registry import DetectorSpec, get_detector_spec
from torchrl_ood.benchmark.store import RunStore
from torchrl_ood.data import read_transitions
from torchrl_ood.detectors.base import OODDetector
from torchrl_ood.evaluation import cell_row, false_alarm_row, split_episodes
from torchrl_ood.monitor import split_calibration
from torchrl_ood.thresholds import compute_threshold

FIG1_CONDITIONS = ("force-severe", "action_factor-severe")
_FIG1_TRACES = 20  # particles per member kept for the Fig. 1 plot


def collect_job(config_json: str, root: str, task: str, condition: str) -> dict:
    """Collect and store one condition's episodes (no-op when stored)."""
    config = BenchmarkConfig.from_json(config_json)
    collect_condition(config, RunStore(root), task, condition)
    return {"task": task, "condition": condition}


def _split_scores(detector: OODDetector, data: TensorDictBase) -> list[torch.Tensor]:
    """Per-episode scores of a stored batch (episodes contiguous, in time order)."""
    ids = data["collector", "traj_ids"]
    _, counts = torch.unique_consecutive(ids, return_counts=True)
    if detector.sequential:
        return [detector.score(ep) for ep in data.split(counts.tolist())]
    return list(detector.score(data).split(counts.tolist()))


def _per_episode(data: TensorDictBase, key) -> list[torch.Tensor]:
    _, counts = torch.unique_consecutive(data["collector", "traj_ids"], return_counts=True)
    return list(data[key].reshape(data.numel()).split(counts.tolist()))


def _returns(data: TensorDictBase) -> list[float]:
    return [float(r.sum()) for r in _per_episode(data, ("next", "reward"))]


def _fitted(config: BenchmarkConfig, store: RunStore, task: str, spec: DetectorSpec,
            train: TensorDictBase, validation: TensorDictBase) -> tuple[OODDetector, float | None]:
    """The fitted model of ``spec.fit_key`` (loaded when stored) and its fit time in seconds (None when loaded)."""
    path = store.model_path(task, spec.fit_key)
    if path.exists():
        return OODDetector.load(path), None
    detector = spec.factory(task, config)
    torch.manual_seed(config.seed)
    started = time.perf_counter()
    detector.fit(train, validation=validation)
    fit_s = time.perf_counter() - started
    store.save_model(task, spec.fit_key, detector)
    return detector, fit_s


def _thresholds(config: BenchmarkConfig, validation_scores: torch.Tensor) -> dict:
    return {rule: compute_threshold(validation_scores, rule, k=config.k) for rule in ("mean", "max", "k_max")}


def _fig1_artifact(store: RunStore, task: str, detector: OODDetector, conditions: list[str]) -> None:
    """Per-particle errors of the first episode of the first Fig. 1 condition present (PEDM only)."""
    condition = next((c for c in FIG1_CONDITIONS if c in conditions), None)
    if condition is None or not hasattr(detector, "particle_errors"):
        return
    data, seeds = store.read_episodes(task, condition)
    episode = data[data["collector", "traj_ids"] == 0]
    with torch.no_grad():
        errors = detector.particle_errors(read_transitions(episode, detector.keys))  # [B, T, K]
    traces = errors[:, :, :_FIG1_TRACES].permute(0, 2, 1).reshape(-1, errors.shape[1])
    label = episode["next", "ood_label"].flatten()
    store.write_json(f"artifacts/fig1-{task}.json", {
        "task": task, "condition": condition, "seed": seeds[0],
        "onset": int(label.nonzero()[0]) if label.any() else None,
        "particles": traces.round(decimals=5).tolist(),
        "score": errors.amin((0, 2)).round(decimals=5).tolist(),
    })


def _calibrated(config: BenchmarkConfig, store: RunStore, task: str, spec: DetectorSpec, fitted: OODDetector,
                train: TensorDictBase) -> tuple[OODDetector, dict]:
    """The calibrated alarm of ``spec`` on the stored ``"nominal-cal"`` episodes, and its cells' header fields."""
    if not config.calibration_episodes or not store.has_episodes(task, NOMINAL_CAL):
        raise ValueError(f"{spec.name} is a calibrated alarm: it needs nominal calibration episodes "
                         "(calibration_episodes, --calibration-episodes; 40 for a 5 % budget)")
    calibration, _ = store.read_episodes(task, NOMINAL_CAL)
    stored = len(episode_lengths(calibration))
    if stored != config.calibration_episodes:
        raise ValueError(f"{store.root} holds {stored} nominal-cal episodes of {task}, the config asks for "
                         f"{config.calibration_episodes}; use the stored count or another --out")
    started = time.perf_counter()
    rate = config.false_alarm_rate
    inputs = DetectorInputs(fitted, train, calibration, *split_calibration(calibration, rate, seed=config.seed),
                            rate, config.seed)
    detector = spec.calibrated(inputs)
    return detector, {"kind": "alarm", "false_alarm_rate": rate, "calibration": detector.calibration_,
                      "calibrate_s": time.perf_counter() - started}


def _describe(config: BenchmarkConfig, task: str, condition: str) -> dict:
    cell = {c.key: c for c in config.scenario_cells(task)}.get(condition)
    if cell is None:
        return {"condition": condition, "scenario": condition, "severity": None, "magnitude": None}
    return {"condition": condition, **cell._asdict()}


def fit_score_job(config_json: str, root: str, task: str, fit_key: str) -> dict:
    """Fit (or load) the ``fit_key`` detectors of ``task`` and write every missing result cell.

    Returns ``{"task", "fit_key", "computed"}`` with the number of cells written.
    """
    config = BenchmarkConfig.from_json(config_json)
    store = RunStore(root)
    specs = [s for s in map(get_detector_spec, config.detectors) if s.fit_key == fit_key]
    conditions = [NOMINAL_TEST] + [cell.key for cell in config.scenario_cells(task)]
    todo = {s.name: [c for c in conditions if not store.has_cell(task, s.name, c)] for s in specs}
    fig1 = fit_key == "PEDM" and store.read_json(f"artifacts/fig1-{task}.json") is None
    if not any(todo.values()) and not fig1:
        return {"task": task, "fit_key": fit_key, "computed": 0}
    nominal, _ = store.read_episodes(task, NOMINAL_FIT)
    train, validation = split_episodes(nominal, config.validation_episodes())
    fitted, fit_s = _fitted(config, store, task, specs[0], train, validation)
    if fig1:
        _fig1_artifact(store, task, fitted, conditions)
    nominal_test, _ = store.read_episodes(task, NOMINAL_TEST)
    nominal_return = sum(_returns(nominal_test)) / config.episodes
    computed = 0
    for spec in specs:
        if not todo[spec.name]:
            continue
        header = {"task": task, "detector": spec.name, "fit_key": fit_key, "fit_s": fit_s,
                  "config": json.loads(config_json)}
        if spec.calibrated is not None:
            scorer, alarm = _calibrated(config, store, task, spec, fitted, train)
            header.update(params=scorer.get_params(), **alarm)
        else:
            scorer = spec.scorer(fitted)
            thresholds = _thresholds(config, scorer.score(validation))
            header.update(params=scorer.get_params(), thresholds=thresholds)
        for condition in todo[spec.name]:
            data, seeds = store.read_episodes(task, condition)
            started = time.perf_counter()
            if spec.calibrated is not None:  # scores and alarm metrics in one pass: score_s counts both
                result = (false_alarm_row if condition == NOMINAL_TEST else cell_row)(scorer, data)
                score_s = time.perf_counter() - started
            else:
                scores = _split_scores(scorer, data)
                score_s = time.perf_counter() - started
                if condition == NOMINAL_TEST:
                    result = nominal_cell_metrics(scores, _returns(data), thresholds)
                else:
                    labels = _per_episode(data, ("next", "ood_label"))
                    result = perturbed_cell_metrics(scores, labels, _returns(data), thresholds, nominal_return)
            store.write_cell(task, spec.name, condition,
                             {**header, **_describe(config, task, condition), "seeds": seeds, "score_s": score_s,
                              "policy_sha256": store.read_json(f"episodes/{task}/{condition}.policy.json")["sha256"],
                              **result})
            computed += 1
    return {"task": task, "fit_key": fit_key, "computed": computed}
