"""Time-correlated noise (DEXTER's ARNO / ARNS / ARTS scenarios): uncorrelated noise before the onset, noise from
an autoregressive process after it, so that only the noise's *temporal structure* changes at the onset.

The scenarios come from Nasvytis et al. (AAMAS 2024, code: github.com/LinasNas/DEXTER), who found that per-step
detectors miss anomalies that change the correlation of the noise rather than its size. Each dimension d gets

    x_t = phi_1 x_{t-1} + ... + phi_p x_{t-p} + sigma_e e_t,   e_t ~ N(0, 1) i.i.d.,

scaled to unit stationary variance (sigma_e from statsmodels' ``ArmaProcess.acovf``) and started in its stationary
distribution at every reset, so the noise's level is the same before and after the onset: ``scale_d * x_t`` after
the onset, ``scale_d * e'_t`` (white, unit variance) before it.

Sign convention. ``coefficients`` are the phi above (``(0.95,)``: lag-1 correlation +0.95; ``(0.0, 0.95)``:
lag-2). statsmodels' ``ArmaProcess`` takes the lag polynomial ``[1, -phi_1, -phi_2]``, so a coefficient ``0.95``
passed to it directly means phi = -0.95. DEXTER's discrete envs (Cartpole, Acrobot, ARTS) negate their configured
coefficients before calling ``ArmaProcess`` (their ``(0.95,)`` is phi = +0.95); its continuous (Reacher) env passes
them unchanged (its ``(0.95,)`` is phi = -0.95, an alternating noise). The suite states which it uses.

- :class:`ARObservationNoise` (ARNO): adds the noise to the observation (``replace=True``: ARTS, the observation is
  replaced by the noise).
- :class:`ARStateNoise` (ARNS): adds the noise to the MuJoCo state (``qpos``, optionally ``qvel``) before each
  transition, so it drives the dynamics; the observation is clean.

Both are :class:`~torchrl_ood.transforms.perturbations.base.ScheduledPerturbation` s: ``("next", "ood_label")`` is True
from the onset of their :class:`InjectionSchedule` on, partial resets of batched envs restart only those sub-envs'
noise, and the schedule's magnitude scales the noise. statsmodels is an optional extra (``torchrl-ood[dexter]``).

Example:
    >>> from torchrl.envs import GymEnv, TransformedEnv
    >>> noise = ARObservationNoise((0.95,), scale=0.1, seed=0, schedule=InjectionSchedule(step=5))
    >>> still = lambda td: td.set("action", torch.zeros(1))  # zero force: the pole stays up for these 8 steps
    >>> td = TransformedEnv(GymEnv("InvertedPendulum-v5"), noise).rollout(8, still, break_when_any_done=False)
    >>> td["next", "ood_label"][:, 0].tolist()
    [False, False, False, False, False, True, True, True]
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco
import numpy as np
import torch
from torchrl.data import Composite

from torchrl_ood.transforms.perturbations.base import ScheduledPerturbation
from torchrl_ood.transforms.perturbations.physics import PhysicsPerturbation
from torchrl_ood.transforms.perturbations.schedule import InjectionSchedule, resolve_seed

__all__ = ["ARObservationNoise", "ARProcess", "ARStateNoise"]


class ARProcess:
    """A unit-variance AR(p) noise source: stationary start, one step for a batch of streams.

    Args:
        coefficients: phi_1..phi_p (see the module docstring); the process must be stationary.

    Example:
        >>> source = ARProcess((0.95,))
        >>> round(source.innovation_std, 4)  # sqrt(1 - 0.95^2)
        0.3122
        >>> x, history = source.step(source.start((3,), torch.Generator().manual_seed(0)), torch.Generator())
        >>> x.shape, history.shape
        (torch.Size([3]), torch.Size([3, 1]))
    """

    def __init__(self, coefficients: Sequence[float]):
        from statsmodels.tsa.arima_process import ArmaProcess  # optional extra torchrl-ood[dexter]

        phi = [float(c) for c in coefficients]
        if not phi or not all(math.isfinite(c) for c in phi):
            raise ValueError(f"coefficients must be one or more finite numbers, got {coefficients!r}")
        process = ArmaProcess(np.r_[1.0, -np.asarray(phi)], [1.0])  # statsmodels: the lag polynomial 1 - sum phi L^i
        if not process.isstationary:
            raise ValueError(f"the AR process with phi={phi} is not stationary (a root of 1 - sum phi_i z^i lies "
                             "inside the unit circle)")
        gamma = process.acovf(len(phi) + 1)  # autocovariances for unit innovations
        self.phi = torch.tensor(phi, dtype=torch.float64)
        self.innovation_std = float(1.0 / math.sqrt(gamma[0]))
        lags = np.array([[gamma[abs(i - j)] for j in range(len(phi))] for i in range(len(phi))]) / gamma[0]
        self._chol = torch.from_numpy(np.linalg.cholesky(lags + 1e-12 * np.eye(len(phi))))

    def start(self, shape: Sequence[int], generator: torch.Generator) -> torch.Tensor:
        """Stationary lag vectors [*shape, p] (x_{t-1}, ..., x_{t-p}) for new streams."""
        draw = torch.randn(*shape, len(self.phi), generator=generator, dtype=torch.float64)
        return draw @ self._chol.T

    def step(self, history: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(x_t [*shape], new history) from the lag vectors ``history`` [*shape, p]."""
        e = torch.randn(history.shape[:-1], generator=generator, dtype=torch.float64)
        x = (history * self.phi).sum(-1) + self.innovation_std * e
        return x, torch.cat([x.unsqueeze(-1), history[..., :-1]], -1)


class _ARNoise:
    """The noise state shared by both transforms: per-stream lag vectors, white before the onset, AR after."""

    def _init_state(self) -> None:
        super()._init_state()
        self._history: torch.Tensor | None = None  # [*batch, size, p] lag vectors of every stream

    def _init_noise(self, coefficients, scale, seed: int | None) -> None:
        self.coefficients = tuple(float(c) for c in coefficients)
        self.scale = np.asarray(scale, dtype=np.float64).reshape(-1)
        if self.scale.size == 0 or not np.isfinite(self.scale).all() or (self.scale < 0).any():
            raise ValueError(f"scale must be finite and >= 0 (one value, or one per dimension), got {scale!r}")
        self.generator = torch.Generator()
        self.generator.manual_seed(resolve_seed(seed))
        self._source = ARProcess(self.coefficients)

    def _check_size(self, size: int, what: str) -> None:
        if self.scale.size not in (1, size):
            raise ValueError(f"{type(self).__name__}: scale has {self.scale.size} values, but {what} has {size}")

    def _restart(self, mask: torch.Tensor, size: int) -> None:
        """Fresh stationary lag vectors for the streams of the sub-envs in ``mask``."""
        fresh = self._source.start((*mask.shape, size), self.generator)
        if self._history is None or self._history.shape[:-1] != fresh.shape[:-1]:
            self._history = fresh
        else:
            self._history = torch.where(mask[..., None, None], fresh, self._history)

    def _draw(self, active: torch.Tensor, size: int, rows: torch.Tensor | None = None) -> torch.Tensor:
        """Noise [*batch, size] (float64): AR where ``active``, white elsewhere, both scaled; only the streams of
        ``rows`` (default: all sub-envs) advance."""
        if self._history is None or self._history.shape[:-2] != active.shape:
            self._restart(torch.ones(active.shape, dtype=torch.bool), size)
        correlated, history = self._source.step(self._history, self.generator)
        self._history = history if rows is None else torch.where(rows[..., None, None], history, self._history)
        white = torch.randn(correlated.shape, generator=self.generator, dtype=torch.float64)
        noise = torch.where(active.unsqueeze(-1), correlated, white)
        return noise * torch.from_numpy(self.scale) * self.schedule.magnitude

    def _describe(self) -> str:
        scale = self.scale.tolist()
        return f"coefficients={self.coefficients}, scale={scale[0] if len(scale) == 1 else scale}"


class ARObservationNoise(_ARNoise, ScheduledPerturbation):
    """ARNO: AR noise added to the observation from the onset (white noise of the same scale before it).

    Args:
        coefficients: phi_1..phi_p of the AR process after the onset (``(0.95,)`` lag-1, ``(0.0, 0.95)`` lag-2).
        scale: noise standard deviation, one value or one per observation dimension.
        replace: replace the observation by the noise (ARTS) instead of adding it.
        observation_key: the corrupted entry. seed: seeds the noise. schedule: the onset.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("InvertedPendulum-v5"), ARObservationNoise((0.0, 0.95), 1.0, replace=True,
        ...                                                                        seed=0))
        >>> td = env.rollout(3, break_when_any_done=False)
        >>> bool(td["next", "ood_label"].all())
        True
    """

    def __init__(self, coefficients: Sequence[float], scale: float | Sequence[float] = 1.0, *, replace: bool = False,
                 observation_key="observation", seed: int | None = None, schedule: InjectionSchedule | None = None):
        ScheduledPerturbation.__init__(self, schedule=schedule, in_keys=[observation_key], out_keys=[observation_key])
        self._init_noise(coefficients, scale, seed)
        self.replace, self.observation_key = bool(replace), observation_key

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.observation_key not in observation_spec.keys(True):
            raise KeyError(f"{type(self).__name__}: {self.observation_key!r} is not an observation of this env")
        self._check_size(observation_spec[self.observation_key].shape[-1], repr(self.observation_key))
        return super().transform_observation_spec(observation_spec)

    def _corrupt(self, td, active: torch.Tensor, rows: torch.Tensor | None = None):
        obs = td.get(self.observation_key)
        self._check_size(obs.shape[-1], repr(self.observation_key))
        noise = self._draw(active, obs.shape[-1], rows).to(obs.device, obs.dtype)
        corrupted = noise if self.replace else obs + noise
        if rows is not None:  # a partial reset: only the sub-envs that were reset get a new first observation
            corrupted = torch.where(rows.unsqueeze(-1).to(obs.device), corrupted, obs)
        td.set(self.observation_key, corrupted)
        return td

    def _on_reset(self, mask, tensordict_reset):
        self._restart(mask, tensordict_reset.get(self.observation_key).shape[-1])
        self._corrupt(tensordict_reset, self.active(), rows=mask)

    def _perturb_next(self, next_tensordict, active):
        return self._corrupt(next_tensordict, active)

    def _describe(self):
        return f"{super()._describe()}, replace={self.replace}"


class ARStateNoise(_ARNoise, PhysicsPerturbation):
    """ARNS: AR noise added to the MuJoCo state before every transition from the onset (white before it).

    The noise is added to ``qpos`` (``scale`` with one value or ``nq`` values) or to ``qpos`` and ``qvel``
    (``nq + nv`` values), then ``mj_forward`` recomputes the derived quantities; the step that follows integrates
    from the noisy state. A scale of 0 leaves a coordinate alone (e.g. Reacher's target position). Like every
    physics perturbation it binds to one MuJoCo env: put it inside each worker's env factory of a batched env.

    Args:
        coefficients: phi_1..phi_p after the onset. scale: per coordinate (see above).
        seed: seeds the noise. schedule: the onset.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("InvertedPendulum-v5"), ARStateNoise((0.95,), [0.0, 0.01], seed=0))
        >>> env.rollout(4, break_when_any_done=False)["next", "ood_label"].all().item()
        True
    """

    def __init__(self, coefficients: Sequence[float], scale: float | Sequence[float] = 1.0, *, seed: int | None = None,
                 schedule: InjectionSchedule | None = None):
        PhysicsPerturbation.__init__(self, schedule=schedule)
        self._init_noise(coefficients, scale, seed)

    def _validate(self):
        nq, nv = self._model.nq, self._model.nv
        if self.scale.size not in (1, nq, nq + nv):
            raise ValueError(f"ARStateNoise: scale has {self.scale.size} values; give 1, nq={nq} (qpos) or "
                             f"nq + nv={nq + nv} (qpos and qvel)")
        self._size = nq if self.scale.size in (1, nq) else nq + nv

    def _on_reset(self, mask, tensordict_reset):
        self._bind()
        self._restart(mask.reshape(()), self._size)

    def _prepare(self, active: torch.Tensor) -> None:
        self._bind()
        noise = self._draw(active.reshape(()), self._size).numpy()
        nq = self._model.nq
        self._data.qpos[:] += noise[:nq]
        if self._size > nq:
            self._data.qvel[:] += noise[nq:]
        mujoco.mj_forward(self._model, self._data)

    def _engage(self) -> None:
        """Nothing to engage: the noise is added in ``_prepare``."""

    def _restore(self) -> None:
        """Nothing to restore: the env's reset restores the state."""
