"""The visibility oracle on the panel: per (env, policy, fault), how much the fault changes the next state.

For each fault of a stored panel run, the first ``episodes`` (default :data:`EPISODES`) of that cell's seeds are
rolled again with :func:`~torchrl_ood.oracle.oracle_rollout`: the same env seed, onset, fault noise and sensor
dimension as the stored episode (all drawn from the episode seed), the cell's policy built afresh per episode (a
random policy's action noise then restarts from its seed, so an episode of a random policy is not the stored one
step for step; the shipped policies are deterministic). A step's scaled effect is ``max_d |effect_d| / sigma_d``
(``reduce="max"``: the most visible dimension), ``sigma_d`` the (env, policy)'s PEDM residual standard deviation on
its held-out nominal episodes (:func:`~torchrl_ood.oracle.residual_spread`). A cell's **visibility** is the median
over its episodes of the share of post-onset steps whose scaled effect exceeds 1; a cell is **visible** when its
visibility is at least :data:`VISIBLE`. Sensor faults need no model of their own: the nominal copy reads the true
state, so their effect is the corruption itself.

Cached per (env, policy) under ``OUT/visibility/ENV/POLICY.json``; a rerun computes the missing faults only.

Example:
    >>> import tempfile
    >>> from torchrl_ood.benchmark.panel_cells import PanelConfig, pair_job
    >>> cfg = PanelConfig(envs=["reacher"], faults=["push"], random_policies=1, train=2, calibration=24,
    ...                   held_out=2, per_fault=2, max_steps=12, hidden=[8], members=2, max_epochs=1)
    >>> out = tempfile.mkdtemp()
    >>> _ = pair_job(cfg.to_json(), out, "reacher", "random-0", ["PEDM per-step"])
    >>> cell = pair_visibility(cfg.to_json(), out, "reacher", "random-0", episodes=1)["faults"]["push"]
    >>> cell["pre_onset_max"], cell["visibility"] > 0
    (0.0, True)
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import torch

from torchrl_ood.benchmark.panel import get_fault
from torchrl_ood.benchmark.panel_cells import PanelConfig, _Pair
from torchrl_ood.benchmark.panel_faults import perturbed_env
from torchrl_ood.benchmark.panel_policies import make_policy
from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.oracle import nominal_copy, oracle_rollout, residual_spread, scenario_visibility

EPISODES = 3
REDUCE = "max"
VISIBLE = 0.5
UNIT = "the (env, policy)'s PEDM residual std per observation dimension on its held-out nominal episodes"
RULE = (f"a cell is visible when its visibility (median over its first N episodes of the share of post-onset steps "
        f"whose effect, max over dimensions of |effect_d| / sigma_d, exceeds 1) is at least {VISIBLE}")

__all__ = ["EPISODES", "VISIBLE", "RULE", "cell_visibility", "pair_visibility", "visibility_rows",
           "visibility_summary"]


def _finite(value: float) -> float | None:
    return None if value is None or math.isnan(value) else round(float(value), 4)


def cell_visibility(pair: _Pair, fault: str, seeds: list[int], obs_std: list[float], spread: torch.Tensor, copy,
                    reduce: str = REDUCE) -> dict:
    """The oracle record of one (env, policy, fault) on the episodes of ``seeds`` (see :func:`visibility_summary`),
    its per-step effects reduced over the dimensions by ``reduce``."""
    env, runs = pair.nominal_env(), []
    for seed in seeds:
        policy, _ = make_policy(pair.env_name, pair.policy_name, env)
        perturbed = perturbed_env(env, fault, seed, obs_std, horizon=pair.steps)
        perturbed.set_seed(seed)
        with torch.no_grad():
            runs.append(oracle_rollout(perturbed, policy, pair.steps, nominal=copy))
        perturbed.reset()  # restores the nominal model before the next episode's fault binds to it
    return visibility_summary(runs, spread, seeds, reduce)


def visibility_summary(runs: list, spread: torch.Tensor, seeds: list[int], reduce: str = REDUCE) -> dict:
    """A cell's stored oracle record from its episodes' :class:`~torchrl_ood.oracle.OracleRollout` and seeds."""
    summary = scenario_visibility(runs, spread, reduce)
    return {"visibility": _finite(summary["visibility"]), "scaled_effect": _finite(summary["scaled_effect"]),
            "pre_onset_max": _finite(summary["pre_onset_max"]), "seeds": seeds,
            "per_episode": [_finite(v) for v in summary["episodes"]],
            "reached_onset": sum(bool(r.label.any()) for r in runs)}


def pair_visibility(config_json: str, out: str, env: str, policy: str, faults: list[str] | None = None,
                    episodes: int = EPISODES, verbose: bool = False) -> dict:
    """The visibility of every fault (default: the config's) of one stored (env, policy), cached and resumable.

    Needs the pair's stored episodes and PEDM (``torchrl-ood panel`` first); a cache of another ``episodes``
    count raises ``ValueError``. Returns the cached record: ``{"env", "policy", "episodes", "reduce", "unit",
    "faults": {fault: {"visibility", "scaled_effect", "pre_onset_max", "seeds", "per_episode", "reached_onset",
    "seconds"}}}``.
    """
    config = PanelConfig.from_json(config_json)
    faults = [get_fault(f).name for f in (config.faults if faults is None else faults)]
    path = Path(out) / "visibility" / env / f"{policy}.json"
    record = json.loads(path.read_text()) if path.exists() else {
        "env": env, "policy": policy, "episodes": episodes, "reduce": REDUCE, "unit": UNIT, "faults": {}}
    if record["episodes"] != episodes:
        raise ValueError(f"{path} holds the visibility of {record['episodes']} episodes per fault, asked {episodes}")
    missing = [f for f in faults if f not in record["faults"]]
    if not missing:
        return record
    pair = _Pair(config, out, env, policy)
    if not pair.model.exists():
        raise ValueError(f"no PEDM at {pair.model}: run `torchrl-ood panel --out {out}` for this pair first")
    spread = residual_spread(PEDM.load(pair.model), pair.load("nominal-test")["data"])
    obs_std = pair.observation_std()
    copy = nominal_copy(pair.nominal_env())
    for fault in missing:
        started = time.time()
        seeds = pair.load(fault)["seeds"][:episodes]
        record["faults"][fault] = {**cell_visibility(pair, fault, seeds, obs_std, spread, copy),
                                   "seconds": round(time.time() - started, 1)}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(record, indent=1) + "\n")
    if verbose:
        seconds = sum(record["faults"][f]["seconds"] for f in missing)
        print(f"{env}/{policy}: visibility of {len(missing)} faults in {seconds:.1f} s", flush=True)
    return record


def visibility_rows(out: str, env: str, policy: str) -> list[dict]:
    """The stored visibility of one (env, policy): one row per fault (``cell`` = the fault), none if not computed.

    Example:
        >>> visibility_rows("/nonexistent", "reacher", "random-0")
        []
    """
    path = Path(out) / "visibility" / env / f"{policy}.json"
    if not path.exists():
        return []
    record = json.loads(path.read_text())
    return [{"env": env, "policy": policy, "cell": fault, "episodes": record["episodes"], "reduce": record["reduce"],
             **{k: row[k] for k in ("visibility", "scaled_effect", "pre_onset_max", "reached_onset")}}
            for fault, row in record["faults"].items()]
