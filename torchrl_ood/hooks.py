"""``OODEvalHook``: OOD evaluation inside a training loop, every N frames, logged through the trainer's logger.

Each evaluation runs monitored episodes of the current policy (deterministic exploration) on the nominal env and
on each perturbed version, guarded by a :class:`~torchrl_ood.fallback.FallbackPolicy`, and logs, at the frame
count as step:

- ``ood/nominal/false_alarm_rate``: share of nominal steps flagged; ``ood/nominal/fallback_rate``: share of
  nominal steps on the fallback; ``ood/nominal/return``.
- per scenario ``ood/<scenario>/auroc`` (pooled scores vs. the ground-truth ``ood_label``), ``/flag_rate``
  (share of perturbed steps flagged), ``/fallback_rate`` (share of all steps on the fallback), ``/return``;
  and ``ood/auroc_mean`` over the scenarios.

With ``fallback=None`` (default) the guard runs in shadow mode: actions are the policy's own, so AUROC is the
open-loop detection quality of the paper's protocol, and the fallback rate says how often a fallback *would*
have taken over. With a fallback the episodes are closed-loop (the fallback's actions shape the scored states).
The default guard is a latch confirmed by ``n=3`` consecutive flags: a plain latch (``n=1``) turns the first
isolated false alarm of a nominal episode into a take-over of the rest of it (a 0.7 % per-step false-alarm rate
gave an 87 % nominal fallback rate).

Young policies end episodes early. With ``task=`` and no fixed ``injection``, each scenario's onsets are drawn in
``[2, L)``, ``L`` the shortest nominal episode of this evaluation (at most the task's horizon), so perturbed
episodes as long as the nominal ones contain perturbed steps. A scenario whose episodes still end before the
onset has no perturbed step: its ``auroc`` and ``flag_rate`` are undefined, are not logged, and a
``RuntimeWarning`` says so (as it does when ``auroc_mean`` has no scenario to average).

The detector is a fitted :class:`~torchrl_ood.detectors.base.OODDetector`, or a callable ``nominal -> fitted
detector`` (e.g. :func:`pedm_refitter`) that is refitted on fresh nominal episodes of the current policy at every
evaluation: a policy still learning visits new states, so a detector fitted once goes stale.

Use it as a plain callable in a hand-written loop (``hook(frames, policy)`` evaluates when ``every_n_frames`` more
frames have passed since the last evaluation) or register it on a ``torchrl.trainers.Trainer`` with
:meth:`OODEvalHook.register` (stage ``"post_steps_log"``; the trainer's logger and frame count are used).

Example:
    >>> from torchrl.record.loggers import CSVLogger
    >>> import tempfile
    >>> hook = OODEvalHook("cartpole", detector, every_n_frames=1000, scenarios=["force"], episodes=1,
    ...                    logger=CSVLogger("ood", tempfile.mkdtemp()))  # doctest: +SKIP
    >>> for frames in range(0, 5000, 100):  # your loop  # doctest: +SKIP
    ...     hook(frames, policy)
"""
from __future__ import annotations

import math
import warnings
from typing import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type

from torchrl_ood import metrics
from torchrl_ood.detectors.base import OODDetector
from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.envs import get_task, list_scenarios, make_env
from torchrl_ood.evaluation import collect_episodes, run_episode, split_episodes
from torchrl_ood.fallback import protect
from torchrl_ood.transforms import InjectionSchedule


def pedm_refitter(task: str, validation_episodes: int = 1, rule: str = "max", max_epochs: int = 20,
                  **pedm_kwargs) -> Callable[[TensorDictBase], OODDetector]:
    """A detector factory for :class:`OODEvalHook`: fit PEDM (the task's architecture) on nominal episodes, keep
    the last ``validation_episodes`` to calibrate the threshold with ``rule``.

    Example:
        >>> fit = pedm_refitter("cartpole", max_epochs=5, hidden=(32,))
        >>> callable(fit)
        True
    """
    kwargs = {**get_task(task).pedm_kwargs(), "progress": False, "max_epochs": max_epochs, **pedm_kwargs}

    def fit(nominal: TensorDictBase) -> OODDetector:
        train, validation = split_episodes(nominal, validation_episodes)
        return PEDM.fit(train, **kwargs).calibrate(validation, rule=rule)

    return fit


def summarize(runs: list[TensorDictBase]) -> dict[str, float]:
    """Detection and fallback statistics of monitored, guarded episodes (keys as logged, without prefix).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> ep = TensorDict({"fallback_active": torch.tensor([[False], [True]]),
        ...                  "next": {"ood_flag": torch.tensor([[False], [True]]), "ood_score": torch.tensor([[0.], [2.]]),
        ...                           "ood_label": torch.tensor([[False], [True]]), "reward": torch.ones(2, 1)}}, [2])
        >>> summarize([ep])["auroc"], summarize([ep])["fallback_rate"]
        (1.0, 0.5)
    """
    def cat(key):
        return torch.cat([r.get(key).flatten() for r in runs])

    scores, flags, active = cat(("next", "ood_score")), cat(("next", "ood_flag")), cat("fallback_active")
    labelled = all(("next", "ood_label") in r.keys(True) for r in runs)
    labels = cat(("next", "ood_label")).bool() if labelled else torch.zeros_like(flags, dtype=torch.bool)
    return {
        "auroc": metrics.auroc(scores, labels),
        "flag_rate": float(flags[labels].float().mean()) if labels.any() else math.nan,
        "false_alarm_rate": float(flags[~labels].float().mean()) if (~labels).any() else math.nan,
        "fallback_rate": float(active.float().mean()),
        "return": float(torch.stack([r.get(("next", "reward")).sum() for r in runs]).mean()),
        "episode_length": float(sum(r.numel() for r in runs) / len(runs)),
    }


class OODEvalHook:
    """Periodic OOD evaluation of a policy in training (see the module docstring).

    Args:
        task: a suite task name; builds the nominal / perturbed envs with :func:`torchrl_ood.envs.make_env` and
            sets the horizon. Give ``task`` or ``env_factory``.
        detector: a fitted detector, or a callable ``nominal episodes -> fitted detector`` refitted each time.
        every_n_frames: frames between two evaluations.
        scenarios: perturbation scenarios to run (default: every ``severity`` scenario of the task).
        episodes: monitored episodes per env version (nominal and each scenario).
        logger: a TorchRL logger (``CSVLogger``, ...); :meth:`register` defaults it to the trainer's.
        env_factory: ``(scenario or None, seed) -> env`` (perturbed envs must write ``("next", "ood_label")``).
        policy: the policy to evaluate; may also be passed per call (or taken from the trainer's collector).
        fallback, mode, n, m: the guard (see :func:`torchrl_ood.fallback.protect`); ``fallback=None``: shadow mode.
        severity: scenario severity for ``task``.
        injection: onset step of the perturbation for ``task`` (default: drawn per episode in ``[2, L)``, ``L`` the
            shortest nominal episode of the evaluation, see the module docstring).
        fit_episodes: nominal episodes collected for a refitted detector (at least 3: PEDM holds out episodes).
        max_steps: episode length cap (default: the task's horizon).
        prefix: logged names start with ``"<prefix>/"``.
        seed: env seed of the first evaluation (each evaluation uses new seeds).
        start_frames: frames already collected (a resumed run): the first evaluation is the next multiple of
            ``every_n_frames`` after it.

    Example:
        >>> hook = OODEvalHook("cartpole", pedm_refitter("cartpole", max_epochs=2, hidden=(16,)),
        ...                    every_n_frames=500, scenarios=["force"], episodes=1)
        >>> hook.due(499), hook.due(500)
        (False, True)
    """

    def __init__(self, task: str | None = None, detector=None, every_n_frames: int = 10_000, scenarios=None,
                 episodes: int = 2, logger=None, *, env_factory: Callable[[str | None, int], EnvBase] | None = None,
                 policy=None, fallback=None, mode: str = "latch", n: int = 3, m: int = 1, severity: str = "severe",
                 injection: int | None = None, fit_episodes: int = 5, max_steps: int | None = None,
                 prefix: str = "ood", seed: int = 0, start_frames: int = 0):
        if detector is None:
            raise TypeError("OODEvalHook needs a detector: a fitted OODDetector or a callable nominal -> detector "
                            "(e.g. pedm_refitter(task))")
        if not isinstance(detector, OODDetector) and not callable(detector):
            raise TypeError(f"detector must be an OODDetector or a callable, got {type(detector).__name__}")
        if (task is None) == (env_factory is None):
            raise TypeError("give exactly one of task= (a suite task) or env_factory=(scenario, seed) -> env")
        if every_n_frames < 1 or episodes < 1:
            raise ValueError(f"every_n_frames and episodes must be >= 1, got {every_n_frames}, {episodes}")
        if task is not None:
            horizon = get_task(task).horizon
            if scenarios is None:
                scenarios = [s.scenario for s in list_scenarios(task, severity=severity)]
            def env_factory(scenario, seed, onset_horizon=horizon):
                onset = injection
                if scenario is None:
                    onset = None
                elif onset is None:  # drawn within the episodes the current policy reaches
                    onset = InjectionSchedule(low=2, horizon=max(3, min(horizon, onset_horizon)), seed=seed)
                return make_env(task, scenario, severity, seed=seed, injection=onset)

            max_steps = max_steps or horizon
        self.task, self.detector, self.every_n_frames = task, detector, int(every_n_frames)
        self.scenarios = list(scenarios or [])
        self.episodes, self.logger, self.env_factory, self.policy = int(episodes), logger, env_factory, policy
        self.guard = dict(fallback=fallback, mode=mode, n=n, m=m)
        self.fit_episodes, self.max_steps, self.prefix, self.seed = int(fit_episodes), max_steps, prefix, int(seed)
        self.next_frames = (int(start_frames) // self.every_n_frames + 1) * self.every_n_frames
        self.evaluations = 0
        self.history: list[dict] = []

    def due(self, frames: int) -> bool:
        """Whether an evaluation is due at ``frames`` collected frames."""
        return frames >= self.next_frames

    def __call__(self, frames: int, policy=None) -> dict[str, float] | None:
        """Evaluate and log if due at ``frames``; return the logged values (None when not due)."""
        if not self.due(frames):
            return None
        self.next_frames = (frames // self.every_n_frames + 1) * self.every_n_frames
        return self.evaluate(policy, step=frames)

    def evaluate(self, policy=None, step: int = 0) -> dict[str, float]:
        """Run one evaluation now (nominal + every scenario), log it at ``step`` and return the values."""
        policy = policy if policy is not None else self.policy
        if policy is None:
            raise TypeError("OODEvalHook has no policy: pass policy= to the hook or to the call")
        seed = self.seed + 1000 * self.evaluations
        self.evaluations += 1
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            detector = self.detector
            if not isinstance(detector, OODDetector):
                nominal = collect_episodes(self.env_factory(None, seed), policy, max(3, self.fit_episodes),
                                           self.max_steps)
                with torch.enable_grad():
                    detector = detector(nominal)
            values, onset_horizon = {}, None
            for i, scenario in enumerate([None, *self.scenarios]):
                extra = {} if onset_horizon is None or self.task is None else {"onset_horizon": onset_horizon}
                env, guarded = protect(self.env_factory(scenario, seed + 1 + i, **extra), detector, policy,
                                       **self.guard)
                runs = [run_episode(env, guarded, self.max_steps) for _ in range(self.episodes)]
                stats = summarize(runs)
                if scenario is None:
                    onset_horizon = min(r.numel() for r in runs)
                    keep = ("false_alarm_rate", "fallback_rate", "return")
                elif math.isnan(stats["flag_rate"]):
                    warnings.warn(f"OODEvalHook at step {step}: the {scenario!r} episodes ended before the onset "
                                  f"(episode lengths {[r.numel() for r in runs]}): no perturbed step, so its auroc "
                                  "and flag_rate are undefined and not logged", RuntimeWarning, stacklevel=2)
                    keep = ("fallback_rate", "return")
                else:
                    keep = ("auroc", "flag_rate", "fallback_rate", "return")
                values.update({f"{self.prefix}/{scenario or 'nominal'}/{k}": stats[k] for k in keep})
        aurocs = [values.get(f"{self.prefix}/{s}/auroc", math.nan) for s in self.scenarios]
        aurocs = [a for a in aurocs if not math.isnan(a)]
        if aurocs:
            values[f"{self.prefix}/auroc_mean"] = sum(aurocs) / len(aurocs)
        elif self.scenarios:
            warnings.warn(f"OODEvalHook at step {step}: no scenario has a defined auroc, {self.prefix}/auroc_mean "
                          "is not logged", RuntimeWarning, stacklevel=2)
        if self.logger is not None:
            for key, value in values.items():
                self.logger.log_scalar(key, value, step=step)
        self.history.append({"step": step, **values})
        return values

    def register(self, trainer, policy=None) -> "OODEvalHook":
        """Run this hook on a ``torchrl.trainers.Trainer`` after each batch's optimisation steps.

        Registered at stage ``"post_steps_log"``; logs through ``trainer.logger`` unless the hook has its own
        logger, at ``trainer.collected_frames``; evaluates ``policy``, else the hook's policy, else the
        collector's policy (under deterministic exploration, so exploration noise is off).
        """
        if self.logger is None:
            self.logger = trainer.logger
        chosen = policy if policy is not None else self.policy

        def op(batch):
            self(trainer.collected_frames, chosen if chosen is not None else trainer.collector.policy)

        trainer.register_op("post_steps_log", op)
        return self
