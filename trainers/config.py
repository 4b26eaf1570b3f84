"""The TD3 run configuration: one dataclass, per-task defaults in ``trainers/configs/<task>.json``.

Example:
    >>> from torchrl_ood.trainers.config import TD3Config
    >>> cfg = TD3Config.for_task("cartpole", total_frames=500)
    >>> cfg.task, cfg.total_frames, cfg.batch_size
    ('cartpole', 500, 256)
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchrl_ood.envs import get_task, make_env
from torchrl_ood.envs.randomisation import make_randomised_env
from torchrl_ood.envs.scenarios import SEMANTIC_SCENARIOS, SENSOR_SCENARIOS

CONFIG_DIR = Path(__file__).resolve().parent / "configs"


@dataclass
class TD3Config:
    """Everything a TD3 run depends on. Saved as ``config.json`` in every run directory.

    Defaults are the standard TD3 settings (Fujimoto et al. 2018, author code): 256x256 ReLU MLPs, Adam 3e-4,
    batch 256, gamma 0.99, tau 0.005, policy delay 2, target noise 0.2 clipped at 0.5 and exploration noise
    N(0, 0.1), both scaled by the action bound; one gradient step per collected frame.

    Example:
        >>> TD3Config(task="reacher", total_frames=1000).update_to_data
        1.0
    """

    task: str = "cartpole"
    """Task name of the suite (``torchrl_ood.envs.TASKS``)."""
    seed: int = 0
    """Seed of torch, the replay-buffer sampler and the envs (eval env uses ``seed + 10_000``)."""
    total_frames: int = 100_000
    """Environment frames to collect in total (the run may stop earlier on ``max_minutes``)."""
    max_minutes: float | None = None
    """Wall-clock budget of this process in minutes; the run stops cleanly, checkpoints and exports when reached."""
    init_random_frames: int = 5_000
    """Frames of uniformly random actions before the policy acts (and before any gradient step)."""
    frames_per_batch: int = 100
    """Frames the collector gathers between two rounds of gradient steps."""
    update_to_data: float = 1.0
    """Gradient steps per collected frame (``frames_per_batch * update_to_data`` steps per round)."""
    batch_size: int = 256
    """Replay minibatch size."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity (``LazyTensorStorage``)."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the actor and of each critic."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the two critics."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak factor of the target networks (``SoftUpdate``)."""
    policy_delay: int = 2
    """Critic steps per actor (and target) step."""
    policy_noise: float = 0.2
    """Target-policy smoothing noise std, as a fraction of the action bound."""
    noise_clip: float = 0.5
    """Clip of the target-policy noise, as a fraction of the action bound."""
    exploration_noise: float = 0.1
    """Std of the Gaussian exploration noise (``AdditiveGaussianModule``), as a fraction of the action bound."""
    loss_function: str = "l2"
    """Critic regression loss of ``TD3Loss`` (TD3 uses the squared error)."""
    eval_every: int = 10_000
    """Frames between two deterministic evaluations."""
    eval_episodes: int = 5
    """Episodes per periodic evaluation (the final model card uses 10)."""
    checkpoint_every: int = 10_000
    """Frames between two atomic resumable checkpoints (a killed run loses at most this many)."""
    logger: str = "csv"
    """``"csv"`` (default), ``"tensorboard"`` or ``"none"``."""
    num_threads: int = 1
    """``torch.set_num_threads`` of the run (1 on a shared 2-core machine)."""
    progress: bool = True
    """Show a tqdm progress bar (frames, last return, frames/s)."""
    out_dir: str = "runs/td3"
    """Run directory: ``config.json``, ``checkpoint.safetensors``, ``best_actor.safetensors``, logs."""
    ood_eval_every: int = 0
    """Frames between two OOD evaluations of the actor (``torchrl_ood.hooks.OODEvalHook``: PEDM refitted on the
    current actor's nominal episodes, every severe scenario of the task, fallback in shadow mode), logged under
    ``ood/...``; 0 (default) = off."""
    ood_eval_hidden: list[int] | None = None
    """Hidden widths of the refitted PEDM (default: the task's, ``get_task(task).pedm_kwargs()``); small widths
    keep frequent evaluations cheap."""
    ood_eval_scenarios: list[str] | None = None
    """Scenarios of each OOD evaluation (default: every severe scenario of the task)."""
    ood_eval_episodes: int = 2
    """Monitored episodes per env version (nominal and each scenario) of each OOD evaluation."""
    ood_eval_onset: int | None = None
    """Fixed onset step of the perturbations (default: drawn within the current policy's nominal episode length)."""
    randomise: tuple[str, ...] = ()
    """Domain randomisation (:mod:`torchrl_ood.envs.randomisation`): the semantic scenarios (``"body_mass"``,
    ``"action_factor"``, ``"action_offset"``, ``"action_noise"``, ``"force"``) redrawn at every training and
    evaluation episode, from the suite's ranges with the severe test magnitudes held out; empty (default) = off."""
    randomise_probability: float = 0.5
    """With ``randomise``: the chance that a scenario is perturbed in an episode (independently per scenario)."""
    init_actor: str | None = None
    """Fine-tuning: start the actor (and its target) from this policy, a shipped stem (``"dm-cartpole"``) or a
    ``.safetensors`` actor file, instead of a random init; its hidden sizes must be ``hidden_sizes``. The critics
    start from scratch: pair it with ``critic_warmup_updates`` and ``init_random_frames=0`` (the collector then acts
    with the loaded actor plus exploration noise from the first frame). None (default): random init."""
    critic_warmup_updates: int = 0
    """Gradient steps that train the critics only (the actor is frozen; the target networks still follow), so that
    a loaded ``init_actor`` is not pushed by an untrained critic. 0 (default): the actor trains from the start."""
    handover_from: str | None = None
    """Hand-over training (:mod:`torchrl_ood.trainers.handover`): the primary policy (a shipped stem or an actor
    file) that starts the training episodes a fallback will take over; None (default): off."""
    handover_probability: float = 0.5
    """With ``handover_from``: the chance that a training episode is started by the primary and taken over at a
    step drawn uniformly within the horizon."""
    tags: dict[str, Any] = field(default_factory=dict)
    """Free-form notes stored with the config."""

    @classmethod
    def for_task(cls, task: str, **overrides: Any) -> "TD3Config":
        """Defaults, then ``configs/<task>.json`` (when present), then ``overrides``.

        Example:
            >>> TD3Config.for_task("halfcheetah").init_random_frames
            10000
        """
        get_task(task)  # clear error for unknown tasks
        values: dict[str, Any] = {}
        path = CONFIG_DIR / f"{task}.json"
        if path.is_file():
            values.update(json.loads(path.read_text()))
        values.update({k: v for k, v in overrides.items() if v is not None})
        values["task"] = task
        return cls.from_dict(values)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "TD3Config":
        """Build from a dict (e.g. a saved ``config.json``); unknown keys raise ``ValueError``.

        Example:
            >>> TD3Config.from_dict({"task": "reacher"}).task
            'reacher'
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - names
        if unknown:
            raise ValueError(f"unknown TD3Config fields {sorted(unknown)}; valid: {sorted(names)}")
        values = dict(values)
        if "hidden_sizes" in values:
            values["hidden_sizes"] = tuple(int(h) for h in values["hidden_sizes"])
        if "randomise" in values:
            values["randomise"] = tuple(values["randomise"])
        cfg = cls(**values)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """Raise ``ValueError`` on inconsistent settings.

        Example:
            >>> TD3Config(batch_size=0).validate()
            Traceback (most recent call last):
            ...
            ValueError: batch_size must be >= 1, got 0
        """
        for name in ("total_frames", "frames_per_batch", "batch_size", "buffer_size", "policy_delay",
                     "eval_every", "checkpoint_every", "eval_episodes", "num_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.init_random_frames < 0 or self.critic_warmup_updates < 0:
            raise ValueError(f"init_random_frames and critic_warmup_updates must be >= 0, got "
                             f"{self.init_random_frames}, {self.critic_warmup_updates}")
        if self.ood_eval_every < 0:
            raise ValueError(f"ood_eval_every must be >= 0 (0 = off), got {self.ood_eval_every}")
        if self.ood_eval_episodes < 1 or (self.ood_eval_onset is not None and self.ood_eval_onset < 0):
            raise ValueError(f"ood_eval_episodes must be >= 1 and ood_eval_onset >= 0, got {self.ood_eval_episodes}, "
                             f"{self.ood_eval_onset}")
        if self.logger not in ("csv", "tensorboard", "none"):
            raise ValueError(f"logger must be 'csv', 'tensorboard' or 'none', got {self.logger!r}")
        if self.max_minutes is not None and self.max_minutes <= 0:
            raise ValueError(f"max_minutes must be > 0, got {self.max_minutes}")
        valid = SEMANTIC_SCENARIOS + SENSOR_SCENARIOS
        bad = [s for s in self.randomise if s not in valid]
        if bad:
            raise ValueError(f"randomise: unknown scenarios {bad}; valid: {', '.join(valid)}")
        if not 0.0 < self.randomise_probability <= 1.0:
            raise ValueError(f"randomise_probability must be in (0, 1], got {self.randomise_probability}")
        if not 0.0 < self.handover_probability <= 1.0:
            raise ValueError(f"handover_probability must be in (0, 1], got {self.handover_probability}")

    def make_env(self, seed: int):
        """The env this run trains and evaluates in: the task's nominal env, or its randomised env (``randomise``).

        Example:
            >>> env = TD3Config(task="cartpole", randomise=("force",)).make_env(seed=0)
            >>> type(env.base_env.transform).__name__
            'DomainRandomisation'
        """
        if self.randomise:
            return make_randomised_env(self.task, self.randomise, self.randomise_probability, seed=seed)
        return make_env(self.task, seed=seed)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict of all fields.

        Example:
            >>> TD3Config().to_dict()["gamma"]
            0.99
        """
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        d["randomise"] = list(self.randomise)
        return d

    def save(self, path: str | Path) -> None:
        """Write the config as JSON to ``path``.

        Example:
            >>> import tempfile, os
            >>> TD3Config().save(os.path.join(tempfile.mkdtemp(), "config.json"))
        """
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")
