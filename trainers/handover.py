"""Hand-over training: episodes that the primary policy starts and the learner takes over, as a guarded run does.

A fallback guarding a primary policy is handed the states the primary reached, not those of its own episodes'
starts. On Hopper the robust fallback alone kept 19 and 18 of 20 episodes upright under the action factor and the
action noise, yet taking over from the primary 1–28 steps after the fault's onset it fell in 4 and 9 of 20, 146–644
steps after the take-over (``docs/data/fallback-results.json``): too late for a transient of the switch. The
hypothesis this module tests is that the fallback cannot continue the primary's gait, on which it never trained.
:class:`HandOverExploration` is the collector's policy of such a training run: at each
episode start it draws, with probability ``probability``, a take-over step uniformly within the horizon (else 0);
before it the primary acts (deterministically, as deployed), from it on the learner with its exploration noise.
Every transition goes to the replay buffer (TD3 is off-policy), so the critic also learns the primary's states.

The episode's step comes from TorchRL's ``StepCounter`` (``"step_count"``), which :func:`with_step_counter`
appends to the training env; one env, no batch (the trainer's collector steps a single env).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule
    >>> primary = TensorDictModule(lambda o: torch.zeros(1), in_keys=["observation"], out_keys=["action"])
    >>> learner = TensorDictModule(lambda o: torch.ones(1), in_keys=["observation"], out_keys=["action"])
    >>> policy = HandOverExploration(primary, learner, horizon=10, probability=1.0, seed=0)
    >>> acts = [float(policy(TensorDict(observation=torch.zeros(3), step_count=torch.tensor([t])))["action"])
    ...         for t in range(10)]
    >>> policy.takeover_at, acts == [0.0] * policy.takeover_at + [1.0] * (10 - policy.takeover_at)
    (5, True)
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import StepCounter

__all__ = ["HandOverExploration", "with_step_counter"]


class HandOverExploration(TensorDictModuleBase):
    """The collector's policy of a hand-over training run (see the module docstring).

    Args:
        primary: the deployed policy the learner will guard (acts deterministically before the take-over).
        learner: the exploring learner (actor plus exploration noise).
        horizon: the task's episode length; take-over steps are drawn in ``[0, horizon)``.
        probability: the chance that an episode is handed over (else the learner acts from its first step).
        seed: seed of the take-over draws.
    """

    def __init__(self, primary, learner, horizon: int, probability: float, seed: int):
        super().__init__()
        if not 0.0 < probability <= 1.0 or horizon < 1:
            raise ValueError(f"need 0 < probability <= 1 and horizon >= 1, got {probability}, {horizon}")
        self.primary, self.learner = primary, learner
        self.in_keys = sorted({*primary.in_keys, *learner.in_keys, "step_count"}, key=str)
        self.out_keys = list(learner.out_keys)
        self.horizon, self.probability = int(horizon), float(probability)
        self._rng = np.random.default_rng(seed)
        self.takeover_at = 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        step = int(tensordict.get("step_count").reshape(-1)[0])
        if step == 0:  # a new episode: draw its take-over step
            handed = self._rng.random() < self.probability
            self.takeover_at = int(self._rng.integers(self.horizon)) if handed else 0
        if step < self.takeover_at:
            with torch.no_grad():
                return self.primary(tensordict)
        return self.learner(tensordict)


def with_step_counter(env):
    """``env`` with TorchRL's ``StepCounter`` appended (the episode step :class:`HandOverExploration` reads).

    Example:
        >>> from torchrl_ood.envs import make_env
        >>> with_step_counter(make_env("cartpole", seed=0)).rollout(3)["next", "step_count"].reshape(-1).tolist()
        [1, 2, 3]
    """
    return env.append_transform(StepCounter())
