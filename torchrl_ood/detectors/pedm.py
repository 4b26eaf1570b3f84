"""PEDM: the probabilistic-ensemble dynamics-model detector (paper Algorithm 1, eqs. 1–6).

The ensemble predicts the state change s' − s from z-scored (s, a). A transition's score compares the observed
change with the prediction; by default (the paper's choice) it is the minimum, over K particles drawn from each
of the B members, of the particle's mean squared error. Errors are measured in units of the training data's
per-dimension standard deviation of s' − s, so that no state dimension dominates by its scale alone (the paper
measures raw units; a constant dimension keeps unit scale).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_ood import PEDM
    >>> obs = torch.randn(4, 50, 3); act = torch.randn(4, 50, 1)
    >>> td = TensorDict({"observation": obs, "action": act, "next": {"observation": obs + 0.1 * act}}, [4, 50])
    >>> detector = PEDM.fit(td, hidden=(16, 16), max_epochs=2, progress=False)
    >>> detector.calibrate(td, rule="max").score(td).shape
    torch.Size([4, 50])
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch

from torchrl_ood.data import Transitions, split_by_episode
from torchrl_ood.detectors.base import OODDetector, StepScorer
from torchrl_ood.detectors.ensemble import GaussianEnsemble
from torchrl_ood.detectors.pedm_step import BACKENDS, StepTensors, numpy_backend_error, numpy_step_scorer, \
    torch_step_scorer
from torchrl_ood.detectors.training import fit_device, standardisation, train_epochs
from torchrl_ood.scores import AGGREGATIONS, SCORES, aggregate, mixture_nll, particle_bank, particle_errors, \
    predictive_variance, pvalue_score

_SCORE_CHUNK = 8192


class PEDM(OODDetector):
    """Probabilistic Ensemble Dynamics Model detector.

    Args:
        members: ensemble size B (paper: 5).
        hidden: hidden layer widths (paper: 4×200 HalfCheetah, 3×200 Reacher/Pusher, 3×500 Cartpole;
            ``torchrl_ood.envs.get_task(name).pedm_kwargs()`` gives them per task).
        weight_decay: L2 coefficients ``(first, last)`` spread linearly over the layers, or one per layer.
        probabilistic: Gaussian members (True) or deterministic ones trained by MSE (the Fig. 2 ablation); a
            deterministic member's particles all equal its mean, so its sampling score is its prediction error.
        scoring: ``"sampling"`` (eqs. 4–6), ``"pdf"`` (mixture NLL), ``"cdf"`` (p-value), ``"variance"``.
        aggregation: for the sampling score: ``"min"`` (paper), ``"mean"``, ``"median"``, ``"max"``,
            ``"quantile"`` (with ``quantile``).
        particles: K particles per member (paper: 200); one seeded noise bank, fixed at fit, makes scores
            deterministic and online scores equal to offline ones (within ``SCORE_TOLERANCE``: float32 rounding).
        learning_rate, batch_size, max_epochs, patience: Adam training; training stops when no member's
            held-out MSE improved for ``patience`` epochs, and each member keeps its best held-out weights.
        holdout_fraction: share of episodes held out for model selection when ``fit`` gets no ``validation``.
        bootstrap: each member trains on its own resample with replacement (paper: yes).
        seed: seeds initialisation, bootstrap, shuffling, the hold-out split and the noise bank.
        progress: show a tqdm progress bar while fitting.
        **keys: ``observation_key``, ``action_key``, ``next_observation_key``, ``score_key`` (TorchRL defaults).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_ood import PEDM
        >>> _ = torch.manual_seed(0)
        >>> s, a = torch.randn(3, 40, 2), torch.rand(3, 40, 1)
        >>> data = TensorDict({"observation": s, "action": a, "next": {"observation": s + a}}, [3, 40])
        >>> pedm = PEDM(members=2, hidden=(8,), max_epochs=3, scoring="cdf", progress=False).fit(data)
        >>> faulty = data.clone(); faulty["next", "observation"] = s - a  # the action now pushes the other way
        >>> bool(pedm.score(faulty).median() > pedm.score(data).median())
        True
    """

    def __init__(
        self,
        members: int = 5,
        hidden: Sequence[int] = (200, 200, 200, 200),
        weight_decay: Sequence[float] = (2.5e-5, 1e-4),
        probabilistic: bool = True,
        scoring: str = "sampling",
        aggregation: str = "min",
        quantile: float = 0.5,
        particles: int = 200,
        learning_rate: float = 1e-3,
        batch_size: int = 512,
        max_epochs: int = 200,
        patience: int = 20,
        holdout_fraction: float = 0.1,
        bootstrap: bool = True,
        seed: int = 0,
        progress: bool = True,
        **keys,
    ):
        super().__init__(**keys)
        self.register_buffer("_device", torch.empty(0), persistent=False)  # keeps a .to(device) made before fit
        if scoring not in SCORES:
            raise ValueError(f"unknown scoring {scoring!r}; valid: {', '.join(SCORES)}")
        if aggregation not in AGGREGATIONS:
            raise ValueError(f"unknown aggregation {aggregation!r}; valid: {', '.join(AGGREGATIONS)}")
        if not probabilistic and scoring in ("pdf", "cdf"):
            raise ValueError(f"scoring={scoring!r} needs a predicted variance: use probabilistic=True, or the "
                             "'sampling' (prediction error) or 'variance' (ensemble disagreement) score")
        for name, value in (("members", members), ("particles", particles), ("batch_size", batch_size),
                            ("max_epochs", max_epochs), ("patience", patience)):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if not hidden or min(hidden) < 1:
            raise ValueError(f"hidden must be a non-empty list of positive widths, got {hidden}")
        if not 0.0 < holdout_fraction < 1.0:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {holdout_fraction}")
        self.members, self.hidden, self.weight_decay = int(members), list(hidden), list(weight_decay)
        self.probabilistic, self.scoring, self.aggregation, self.quantile = probabilistic, scoring, aggregation, quantile
        self.particles, self.learning_rate, self.batch_size = int(particles), learning_rate, int(batch_size)
        self.max_epochs, self.patience, self.holdout_fraction = int(max_epochs), int(patience), holdout_fraction
        self.bootstrap, self.seed, self.progress = bootstrap, int(seed), progress
        self.net: GaussianEnsemble | None = None
        self.history_: list[dict] = []

    # ----------------------------------------------------------------------------------------- network
    def _layer_weight_decay(self) -> list[float]:
        n_layers = len(self.hidden) + 1
        if len(self.weight_decay) == n_layers:
            return [float(w) for w in self.weight_decay]
        if len(self.weight_decay) == 2:
            lo, hi = self.weight_decay
            return torch.linspace(lo, hi, n_layers).tolist()
        raise ValueError(f"weight_decay needs 2 values (first, last) or one per layer ({n_layers}), "
                         f"got {self.weight_decay}")

    def _build(self, obs_dim: int, act_dim: int) -> None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.net = GaussianEnsemble(obs_dim + act_dim, obs_dim, self.hidden, self.members, self.probabilistic)
        self.register_buffer("input_mean", torch.zeros(obs_dim + act_dim))
        self.register_buffer("input_std", torch.ones(obs_dim + act_dim))
        self.register_buffer("delta_mean", torch.zeros(obs_dim))
        self.register_buffer("delta_std", torch.ones(obs_dim))
        noise_gen = torch.Generator().manual_seed(self.seed + 1)
        self.register_buffer("noise", torch.randn(self.members, self.particles, obs_dim, generator=noise_gen))
        self._inference_cache = None

    def _inputs(self, data: Transitions) -> torch.Tensor:
        return (torch.cat([data.observation, data.action], -1) - self.input_mean) / self.input_std

    def _targets(self, data: Transitions) -> torch.Tensor:
        return (data.next_observation - data.observation - self.delta_mean) / self.delta_std

    def inference_tensors(self) -> tuple[tuple[torch.Tensor, torch.Tensor], torch.Tensor]:
        """First-layer (weight, bias) with the input z-scoring folded in, and the particle bank of the noise.

        Scoring runs once per env step, where every small op counts: folding saves the normalisation, the bank
        one matmul. Cached, and rebuilt whenever a tensor it derives from changes (in place or by a move).
        """
        first = self.net.hidden[0]
        mean, std = self.input_mean, self.input_std
        sources = (first.weight, first.bias, mean, std, self.noise)
        key = tuple((t.data_ptr(), t._version) for t in sources)
        if self._inference_cache is None or self._inference_cache[0] != key:
            with torch.no_grad():
                weight = first.weight / std[:, None]
                bias = first.bias - (mean / std @ first.weight).unsqueeze(1)
                self._inference_cache = key, (weight, bias), particle_bank(self.noise)
        return self._inference_cache[1:]

    def _predict(self, data: Transitions, first_layer: tuple[torch.Tensor, torch.Tensor]):
        x = torch.cat([data.observation, data.action], -1)
        mean, logvar = self.net(x.unsqueeze(0).expand(self.members, -1, -1), first_layer=first_layer)
        return mean, logvar.exp()

    def predict_delta(self, data: Transitions) -> tuple[torch.Tensor, torch.Tensor]:
        """Members' predicted mean and variance of the normalised state change: [B, N, Ds] each."""
        return self._predict(data, self.inference_tensors()[0])

    # ----------------------------------------------------------------------------------------- fitting
    def _fit(self, train: Transitions, validation: Transitions | None) -> None:
        gen = torch.Generator().manual_seed(self.seed)
        if validation is None:
            train, validation = split_by_episode(train, self.holdout_fraction, gen)
        weight_decay = self._layer_weight_decay()
        device = fit_device(self)
        self._build(train.observation.shape[-1], train.action.shape[-1])
        self.input_mean, self.input_std = standardisation(torch.cat([train.observation, train.action], -1))
        self.delta_mean, self.delta_std = standardisation(train.next_observation - train.observation)
        x, y = self._inputs(train).to(device), self._targets(train).to(device)
        x_val, y_val = self._inputs(validation).to(device), self._targets(validation).to(device)
        self.to(device)

        n, members = x.shape[0], self.members
        rows = (torch.randint(n, (members, n), generator=gen) if self.bootstrap
                else torch.arange(n).expand(members, n)).to(device)
        optimizer = torch.optim.Adam(self.net.parameters(), lr=self.learning_rate, fused=device.type == "cpu")

        def epoch(_: int) -> float:
            order = rows.gather(1, torch.argsort(torch.rand(members, n, generator=gen), dim=1).to(device))
            total = 0.0
            for start in range(0, n, self.batch_size):
                batch = order[:, start : start + self.batch_size]
                loss = self.net.loss(x[batch], y[batch], weight_decay)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                total += loss.item() * batch.shape[1]
            return total / n

        self.history_, self.validation_mse_ = train_epochs(
            self.net, epoch, lambda: self._member_mse(x_val, y_val), self.max_epochs, self.patience,
            desc="PEDM fit", progress=self.progress, val_name="val_mse")

    @torch.no_grad()
    def _member_mse(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        self.net.eval()
        mse = torch.zeros(self.members, device=x.device)
        for start in range(0, x.shape[0], _SCORE_CHUNK):
            xb = x[start : start + _SCORE_CHUNK]
            mean, _ = self.net(xb.unsqueeze(0).expand(self.members, -1, -1))
            mse += (mean - y[start : start + _SCORE_CHUNK]).square().mean(-1).sum(-1)
        return (mse / x.shape[0]).cpu()

    # ----------------------------------------------------------------------------------------- scoring
    def particle_errors(self, data: Transitions) -> torch.Tensor:
        """Per-particle squared errors [B, N, K] (eq. 5), e.g. to plot the paper's Fig. 1."""
        first_layer, bank = self.inference_tensors()
        mean, var = self._predict(data, first_layer)
        return particle_errors(mean, var, self._targets(data), bank)

    def _score_function(self, bank: torch.Tensor) -> Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]:
        """``score(mean, var, target) -> [N]`` of this detector's ``scoring`` (``bank``: the sampling score's noise)."""
        if self.scoring == "sampling":
            how, q = self.aggregation, self.quantile
            return lambda mean, var, target: aggregate(particle_errors(mean, var, target, bank), how, q)
        if self.scoring == "variance":
            return lambda mean, var, target: predictive_variance(mean, var)
        return mixture_nll if self.scoring == "pdf" else pvalue_score

    def _score_chunk(self, data: Transitions) -> torch.Tensor:
        first_layer, bank = self.inference_tensors()
        mean, var = self._predict(data, first_layer)
        return self._score_function(bank)(mean, var, self._targets(data))

    def _score(self, data: Transitions) -> torch.Tensor:
        if len(data) <= _SCORE_CHUNK:
            return self._score_chunk(data)
        chunks = [self._score_chunk(data.select(slice(i, i + _SCORE_CHUNK))) for i in range(0, len(data), _SCORE_CHUNK)]
        return torch.cat(chunks)

    # ----------------------------------------------------------------------------------------- online
    def step_scorer(self, batch_shape: torch.Size, backend: str | None = None) -> StepScorer:
        """One env step's score from tensors prepared here (see :mod:`torchrl_ood.detectors.pedm_step`):
        ``backend="numpy"`` (CPU; the sampling score with min / mean / max, or the variance score) or ``"torch"``
        (any score, any device); ``None``: numpy where it computes this score, torch otherwise. Equal to
        :meth:`score` to float32 rounding; the contract is :meth:`OODDetector.step_scorer`."""
        self._require_fitted()
        if backend is None:
            backend = "numpy" if numpy_backend_error(self.scoring, self.aggregation, self.device) is None else "torch"
        if backend not in BACKENDS:
            raise ValueError(f"unknown step-scorer backend {backend!r}; valid: {', '.join(BACKENDS)}")
        if backend == "numpy" and (error := numpy_backend_error(self.scoring, self.aggregation, self.device)):
            raise ValueError(error)
        first_layer, bank = self.inference_tensors()
        tensors = StepTensors.of(self.net, first_layer, bank, self.delta_mean, self.delta_std, self.probabilistic)
        batch = torch.Size(batch_shape)
        if backend == "torch":
            return torch_step_scorer(tensors, self._score_function(tensors.bank), batch)
        return numpy_step_scorer(tensors, batch, self.scoring, self.aggregation)

    # ----------------------------------------------------------------------------------------- persistence
    def _load_state_tensors(self, tensors):
        self._build(self.observation_dim_, self.action_dim_)
        self.load_state_dict(tensors)
        self.net.eval()
