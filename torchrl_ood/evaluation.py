"""Run a policy for whole episodes, nominal or monitored under a perturbation, and measure detection.

Example:
    >>> from torchrl_ood.envs import make_env
    >>> from torchrl_ood.evaluation import collect_episodes
    >>> data = collect_episodes(make_env("cartpole", seed=0), None, episodes=2)
    >>> data["collector", "traj_ids"].unique().tolist()
    [0, 1]
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, SerialEnv, TransformedEnv
from torchrl.envs.utils import step_mdp

from torchrl_ood import metrics
from torchrl_ood.detectors.base import OODDetector
from torchrl_ood.envs import get_task, make_env
from torchrl_ood.transforms.ood import OODTransform


def run_episode(env: EnvBase, policy, max_steps: int | None = None) -> TensorDictBase:
    """One episode from a fresh reset (until done or ``max_steps``, default the env's horizon); batch [T]."""
    steps = max_steps or int(getattr(env, "_max_episode_steps", 0) or 10_000)
    with torch.no_grad():
        return env.rollout(steps, policy, break_when_any_done=True)


def run_episodes_batched(make_env_fn, env_kwargs: list[dict], policy, max_steps: int) -> list[TensorDictBase]:
    """One episode per ``make_env_fn(**kwargs)``, stepped together in a ``SerialEnv`` (one policy call per step).

    Each sub-env runs from its first reset until its first done (or ``max_steps``); the batch stops once every
    sub-env has finished its episode; a finished sub-env is no longer stepped (TorchRL's partial steps, ``"_step"``)
    and its entries after its last step are cut off. Each sub-env keeps the seed its kwargs give it, so a batch is
    reproduced exactly by the same kwargs in the same order; it is not bit-equal to one-at-a-time
    :func:`run_episode` calls, because a batched policy call rounds differently in float32 and the dynamics
    amplify that.

    Example:
        >>> runs = run_episodes_batched(make_env, [dict(task="cartpole", seed=s) for s in (0, 1)], None, 50)
        >>> [int(r.batch_size[0]) <= 50 for r in runs]
        [True, True]
    """
    batched = SerialEnv(len(env_kwargs), make_env_fn, create_env_kwargs=env_kwargs)  # one function: specs read once
    runs = rollout_first_episodes(batched, policy, max_steps)
    batched.close()
    return runs


def rollout_first_episodes(batched: EnvBase, policy, max_steps: int) -> list[TensorDictBase]:
    """Step a batched env (batch ``[B]``) until every sub-env has finished its first episode; each run [T_i].

    The stepping of :func:`run_episodes_batched` for a batched env built by the caller (e.g. with a monitor and a
    guarded policy appended): a finished sub-env is no longer stepped, its entries after its last step are cut.

    Example:
        >>> env = SerialEnv(2, make_env, create_env_kwargs=[dict(task="cartpole", seed=s) for s in (0, 1)])
        >>> [r.batch_size[0] <= 20 for r in rollout_first_episodes(env, None, 20)]
        [True, True]
    """
    n = batched.batch_size[0]
    steps, finished = [], torch.zeros(n, dtype=torch.bool)
    with torch.no_grad():
        td = batched.reset()
        for _ in range(max_steps):
            td = policy(td) if policy is not None else batched.rand_action(td)
            td.set("_step", ~finished)  # finished sub-envs are not stepped (TorchRL's partial steps)
            td = batched.step(td)
            steps.append(td.exclude("_step"))
            finished = finished | td["next", "done"].reshape(n)
            if finished.all():
                break
            td = step_mdp(td)
    rollout = torch.stack(steps, dim=1)
    done = rollout["next", "done"].reshape(n, -1)
    length = torch.where(done.any(-1), done.float().argmax(-1) + 1, torch.tensor(len(steps)))
    return [rollout[i, : int(length[i])] for i in range(n)]


def collect_episodes(env: EnvBase, policy, episodes: int, max_steps: int | None = None) -> TensorDictBase:
    """``episodes`` consecutive episodes as one flat [N] TensorDict with ``("collector", "traj_ids")``."""
    return flat_episodes([run_episode(env, policy, max_steps) for _ in range(episodes)])


def collect_episodes_batched(task: str, seeds: list[int], policy, max_steps: int | None = None) -> TensorDictBase:
    """One nominal episode of ``task`` per seed, stepped together (:func:`run_episodes_batched`), as one flat [N]
    TensorDict with ``("collector", "traj_ids")`` like :func:`collect_episodes`.

    Example:
        >>> collect_episodes_batched("cartpole", [0, 1], None, 20)["collector", "traj_ids"].unique().tolist()
        [0, 1]
    """
    runs = run_episodes_batched(make_env, [dict(task=task, seed=s) for s in seeds], policy,
                                max_steps or get_task(task).horizon)
    return flat_episodes(runs)


def flat_episodes(runs: list[TensorDictBase]) -> TensorDictBase:
    """Episodes [T_i] as one flat [N] TensorDict, episode ``i`` marked by ``("collector", "traj_ids") == i``.

    Example:
        >>> from tensordict import TensorDict
        >>> runs = [TensorDict({"x": torch.zeros(t)}, [t]) for t in (2, 3)]
        >>> flat_episodes(runs)["collector", "traj_ids"].tolist()
        [0, 0, 1, 1, 1]
    """
    for i, episode in enumerate(runs):
        episode.set(("collector", "traj_ids"), torch.full(episode.batch_size, i, dtype=torch.long))
    return torch.cat(runs)


def split_episodes(data: TensorDictBase, validation_episodes: int) -> tuple[TensorDictBase, TensorDictBase]:
    """Split a :func:`collect_episodes` batch by episode: the last ``validation_episodes`` go to validation."""
    ids = data["collector", "traj_ids"]
    first_val = ids.max() + 1 - validation_episodes
    if validation_episodes < 1 or first_val < 1:
        raise ValueError(f"need at least {validation_episodes + 1} episodes to hold out {validation_episodes}")
    return data[ids < first_val], data[ids >= first_val]


def monitored_episodes(task: str, scenario: str | None, severity: str, detector: OODDetector, policy,
                       episodes: int, seed: int = 0, injection=None) -> list[TensorDictBase]:
    """Episodes of ``task`` under ``scenario`` with ``detector`` monitoring through :class:`OODTransform`."""
    env = TransformedEnv(make_env(task, scenario, severity, seed=seed, injection=injection), OODTransform(detector),
                         auto_unwrap=False)
    horizon = get_task(task).horizon
    return [run_episode(env, policy, horizon) for _ in range(episodes)]


def monitored_episodes_batched(task: str, scenario: str | None, severity: str, detector: OODDetector, policy,
                               seeds: list[int]) -> list[TensorDictBase]:
    """One episode of ``task`` under ``scenario`` per seed (each sub-env its own injection draw), stepped together
    in a ``SerialEnv`` under one batched :class:`OODTransform` (see :func:`rollout_first_episodes`)."""
    kwargs = [dict(task=task, scenario=scenario, severity=severity, seed=s) for s in seeds]
    env = TransformedEnv(SerialEnv(len(seeds), make_env, create_env_kwargs=kwargs), OODTransform(detector),
                         auto_unwrap=False)
    runs = rollout_first_episodes(env, policy, get_task(task).horizon)
    env.close()
    return runs


def detection_metrics(runs: list[TensorDictBase]) -> dict:
    """Pooled AUROC / AP / FPR95 and per-episode alarm statistics of monitored, labelled episodes."""
    scores = torch.cat([r["next", "ood_score"].flatten() for r in runs])
    labels = torch.cat([r["next", "ood_label"].flatten() for r in runs])
    flags = [r["next", "ood_flag"].flatten() for r in runs]
    onsets = []
    for r in runs:
        hit = r["next", "ood_label"].flatten().nonzero()
        onsets.append(int(hit[0]) if hit.numel() else None)
    return {
        "auroc": metrics.auroc(scores, labels),
        "ap": metrics.average_precision(scores, labels),
        "fpr95": metrics.fpr_at_tpr(scores, labels),
        "f1": metrics.f1(torch.cat(flags), labels),
        "return": float(torch.stack([r["next", "reward"].sum() for r in runs]).mean()),
        **metrics.episode_alarm_stats(flags, onsets),
    }


def episode_lengths(data: TensorDictBase) -> list[int]:
    """Lengths of the consecutive episodes of a flat batch (by ``("collector", "traj_ids")``)."""
    return torch.unique_consecutive(data["collector", "traj_ids"], return_counts=True)[1].tolist()


def cell_row(detector: OODDetector, data: TensorDictBase) -> dict:
    """The alarm measurement of a calibrated per-episode detector on a flat batch of labelled perturbed episodes.

    ``detected``: share of episodes whose first alarm (score > ``threshold_``) is at or after the onset (the first
    ``("next", "ood_label")``); ``median_delay``: median of first alarm - onset over the detected episodes (None
    if none); ``pre_onset``: share of episodes alarmed before the onset; ``auroc``: pooled over the batch's steps.

    Example:
        >>> from tensordict import TensorDict
        >>> class Obs:  # any calibrated detector: score() and threshold_ (here: the observation, 0.5)
        ...     threshold_ = 0.5
        ...     def score(self, data): return data["next", "observation"][:, 0]
        >>> det = Obs()
        >>> x = torch.tensor([0., 0., 1., 1., 0., 1., 0., 0.]).unsqueeze(-1)
        >>> data = TensorDict({"observation": x, "action": x, "next": {"observation": x, "ood_label": x > 0.5},
        ...                    "collector": {"traj_ids": torch.tensor([0] * 4 + [1] * 4)}}, [8])
        >>> cell_row(det, data)
        {'episodes': 2, 'detected': 1.0, 'median_delay': 0.0, 'pre_onset': 0.0, 'auroc': 1.0}
    """
    scores = detector.score(data).flatten()
    labels = data["next", "ood_label"].flatten().bool()
    detected = pre = 0
    delays = []
    for s, y in zip(scores.split(episode_lengths(data)), labels.split(episode_lengths(data))):
        onset = int(y.nonzero()[0]) if y.any() else len(y)
        hits = (s > detector.threshold_).nonzero()
        first = int(hits[0]) if hits.numel() else None
        if first is not None and first < onset:
            pre += 1
        elif first is not None:
            detected += 1
            delays.append(first - onset)
    n = len(episode_lengths(data))
    median = float(torch.tensor(delays, dtype=torch.float).quantile(0.5)) if delays else None
    return {"episodes": n, "detected": detected / n, "median_delay": median, "pre_onset": pre / n,
            "auroc": metrics.auroc(scores, labels)}


def false_alarm_row(detector: OODDetector, data: TensorDictBase) -> dict:
    """Held-out nominal false alarms of a calibrated per-episode detector: ``false_alarms`` of ``episodes`` whose
    maximum exceeds ``threshold_``, with the Clopper-Pearson 95 % interval ``ci``."""
    maxima = detector.episode_maxima(data)
    k, n = int((maxima > detector.threshold_).sum()), maxima.numel()
    low, high = metrics.clopper_pearson(k, n)
    return {"false_alarms": k, "episodes": n, "ci": [round(low, 4), round(high, 4)]}
