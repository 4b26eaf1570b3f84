"""The paper's recurrent baselines: LSTM / LSTM+ dynamics predictors and RIQN (Danesh & Fern 2021).

Both read an episode in time order and predict, at every step t, the state change s_{t+1} − s_t from the history
s_0..s_t (LSTM+ and, optionally, RIQN also from the actions a_0..a_t); the score of transition t compares that
prediction with the observed change. Inputs and changes are z-scored with the training data's statistics, so
scores are in units of each dimension's typical change (as PEDM's).

Offline, ``score`` groups the transitions by episode (rows of a [episodes, T] batch, split at ``("next", "done")``,
or the collector's ``("collector", "traj_ids")``) and runs each episode from a zero hidden state, in the order its
rows appear — a time-ordered rollout or collector batch, not a shuffled replay-buffer sample. Online, inside
:class:`~torchrl_ood.transforms.ood.OODTransform`, the hidden state is kept per sub-env and zeroed when that
sub-env resets, so the online scores of an episode equal its offline scores (within ``SCORE_TOLERANCE``, float32
rounding). A non-finite transition scores
``+inf`` and enters the recurrence as zeros, identically online and offline.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_ood import LSTMDetector
    >>> obs = torch.randn(4, 50, 3)
    >>> td = TensorDict({"observation": obs, "action": torch.randn(4, 50, 1),
    ...                  "next": {"observation": obs + 0.1}}, [4, 50])
    >>> det = LSTMDetector.fit(td, num_layers=2, hidden_size=8, max_epochs=2, progress=False)
    >>> det.score(td).shape
    torch.Size([4, 50])
"""
from __future__ import annotations

import math

import torch
from torch import nn

from torchrl_ood.data import Transitions, split_by_episode
from torchrl_ood.detectors.base import OODDetector
from torchrl_ood.detectors.training import fit_device, standardisation, train_epochs


class _Episodes:
    """Flat transitions laid out as padded episodes: ``pad(x)`` [N, D] → [E, T, D], ``unpad(y)`` [E, T] → [N]."""

    def __init__(self, episode: torch.Tensor):
        _, self.index, counts = torch.unique(episode, return_inverse=True, return_counts=True)
        order = torch.argsort(self.index, stable=True)
        starts = counts.cumsum(0) - counts
        self.step = torch.empty_like(self.index)
        self.step[order] = torch.arange(len(order)) - starts[self.index[order]]
        self.shape = (len(counts), int(counts.max()))
        self.lengths = counts

    def pad(self, x: torch.Tensor) -> torch.Tensor:
        out = x.new_zeros(*self.shape, x.shape[-1])
        out[self.index, self.step] = x
        return out

    def mask(self) -> torch.Tensor:
        return torch.arange(self.shape[1]).unsqueeze(0) < self.lengths.unsqueeze(-1)

    def unpad(self, y: torch.Tensor) -> torch.Tensor:
        return y[self.index.to(y.device), self.step.to(y.device)]


class _SequenceDetector(OODDetector):
    """Shared part of the recurrent detectors: normalisation, episode batching, training, online stepping.

    Subclasses build ``self.net`` in ``_build_net(in_dim, out_dim)`` and implement ``_state_shape``,
    ``_forward(x [E, T, in], state [E, ...]) -> (out, state)``, ``_step_scores(out, y) -> [E, T]`` and
    ``_loss(x, y, mask, progress, state) -> (loss, state)`` (``progress`` in [0, 1] over the epochs; ``None`` for
    the validation loss).
    """

    sequential = True

    def __init__(self, use_actions: bool = False, learning_rate: float = 1e-3, batch_episodes: int = 16,
                 bptt_steps: int | None = 100, max_epochs: int = 100, patience: int = 20, grad_clip: float = 1.0,
                 holdout_fraction: float = 0.1, seed: int = 0, progress: bool = True, **keys):
        super().__init__(**keys)
        self.register_buffer("_device", torch.empty(0), persistent=False)  # keeps a .to(device) made before fit
        for name, value in (("batch_episodes", batch_episodes), ("max_epochs", max_epochs), ("patience", patience)):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if not 0.0 < holdout_fraction < 1.0:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {holdout_fraction}")
        if bptt_steps is not None and int(bptt_steps) < 1:
            raise ValueError(f"bptt_steps must be >= 1 or None, got {bptt_steps}")
        self.bptt_steps = None if bptt_steps is None else int(bptt_steps)
        self.use_actions, self.learning_rate, self.batch_episodes = bool(use_actions), learning_rate, int(batch_episodes)
        self.max_epochs, self.patience, self.grad_clip = int(max_epochs), int(patience), float(grad_clip)
        self.holdout_fraction, self.seed, self.progress = holdout_fraction, int(seed), progress
        self.net: nn.Module | None = None
        self.history_: list[dict] = []

    # ----------------------------------------------------------------------------------------- network
    _state_shape: tuple[int, ...]

    def _build_net(self, in_dim: int, out_dim: int) -> None:
        raise NotImplementedError

    def _forward(self, x: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def _step_scores(self, out: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _loss(self, x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor, progress: float | None,
              state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def _build(self, obs_dim: int, act_dim: int) -> None:
        in_dim = obs_dim + (act_dim if self.use_actions else 0)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self._build_net(in_dim, obs_dim)
        self.register_buffer("input_mean", torch.zeros(in_dim))
        self.register_buffer("input_std", torch.ones(in_dim))
        self.register_buffer("delta_mean", torch.zeros(obs_dim))
        self.register_buffer("delta_std", torch.ones(obs_dim))

    def _raw_inputs(self, data: Transitions) -> torch.Tensor:
        return torch.cat([data.observation, data.action], -1) if self.use_actions else data.observation

    def _inputs(self, data: Transitions) -> torch.Tensor:
        return (self._raw_inputs(data) - self.input_mean) / self.input_std

    def _targets(self, data: Transitions) -> torch.Tensor:
        return (data.next_observation - data.observation - self.delta_mean) / self.delta_std

    def _padded(self, data: Transitions) -> tuple[_Episodes, torch.Tensor, torch.Tensor]:
        layout = _Episodes(data.episode.cpu())
        return layout, layout.pad(self._inputs(data)), layout.pad(self._targets(data))

    # ----------------------------------------------------------------------------------------- fitting
    def _fit(self, train: Transitions, validation: Transitions | None) -> None:
        gen = torch.Generator().manual_seed(self.seed)
        if validation is None:
            train, validation = split_by_episode(train, self.holdout_fraction, gen)
        device = fit_device(self)
        self._build(train.observation.shape[-1], train.action.shape[-1])
        self.input_mean, self.input_std = standardisation(self._raw_inputs(train))
        self.delta_mean, self.delta_std = standardisation(train.next_observation - train.observation)
        layout, x, y = self._padded(train)
        val_layout, x_val, y_val = self._padded(validation)
        self.to(device)
        x, y, x_val, y_val = x.to(device), y.to(device), x_val.to(device), y_val.to(device)
        mask, val_mask = layout.mask().to(device), val_layout.mask().to(device)
        optimizer = torch.optim.Adam(self.net.parameters(), lr=self.learning_rate)
        n_episodes = x.shape[0]

        def epoch(i: int) -> float:
            order = torch.randperm(n_episodes, generator=gen)
            progress = i / max(1, self.max_epochs - 1)
            total, counted = 0.0, 0
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.seed + 1 + i)  # dropout and the losses' own sampling
                for start in range(0, n_episodes, self.batch_episodes):
                    rows = order[start : start + self.batch_episodes].to(device)
                    steps = int(mask[rows].sum(-1).max())
                    state = self.init_state(torch.Size([len(rows)]))
                    chunk = self.bptt_steps or steps
                    for t0 in range(0, steps, chunk):  # truncated backpropagation through time
                        window = slice(t0, t0 + chunk)
                        loss, state = self._loss(x[rows, window], y[rows, window], mask[rows, window], progress,
                                                 state)
                        state = state.detach()
                        optimizer.zero_grad(set_to_none=True)
                        loss.backward()
                        nn.utils.clip_grad_norm_(self.net.parameters(), self.grad_clip)
                        optimizer.step()
                        n_valid = int(mask[rows, window].sum())
                        total, counted = total + loss.item() * n_valid, counted + n_valid
            return total / counted

        def validate() -> float:
            return float(self._loss(x_val, y_val, val_mask, None, self.init_state(torch.Size([len(x_val)])))[0])

        self.history_, self.validation_loss_ = train_epochs(self.net, epoch, validate, self.max_epochs, self.patience,
                                                            desc=f"{type(self).__name__} fit", progress=self.progress)

    # ----------------------------------------------------------------------------------------- scoring
    def _score(self, data: Transitions) -> torch.Tensor:
        layout, x, y = self._padded(data)
        out, _ = self._forward(x, self.init_state(torch.Size([x.shape[0]])))
        return layout.unpad(self._step_scores(out, y))

    # ----------------------------------------------------------------------------------------- online
    def init_state(self, batch_shape: torch.Size) -> torch.Tensor:
        """Zero hidden state of shape [*batch_shape, *state_shape] (one per sub-env)."""
        return torch.zeros(*batch_shape, *self._state_shape, device=self.device)

    def reset_state(self, state: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """Zero the hidden state of the sub-envs where ``mask`` is True (all of them if ``mask`` is None)."""
        if mask is None:
            return torch.zeros_like(state)
        mask = mask.to(state.device).reshape(*mask.shape, *(1,) * len(self._state_shape))
        return torch.where(mask, torch.zeros((), device=state.device), state)

    def _score_step(self, data: Transitions, state: torch.Tensor | None):
        n = len(data)
        if state is None:
            state = self.init_state(torch.Size([n]))
        out, hidden = self._forward(self._inputs(data).unsqueeze(1), state.reshape(n, *self._state_shape))
        return self._step_scores(out, self._targets(data).unsqueeze(1))[:, 0], hidden.reshape(state.shape)

    # ----------------------------------------------------------------------------------------- persistence
    def _load_state_tensors(self, tensors):
        self._build(self.observation_dim_, self.action_dim_)
        self.load_state_dict(tensors)
        self.net.eval()


class LSTMDetector(_SequenceDetector):
    """Stacked LSTM predicting each step's state change; score = the step's mean squared error (paper's LSTM;
    LSTM+ with ``use_actions=True``).

    Architecture (paper appendix): LSTM (``num_layers`` × ``hidden_size``, dropout between layers) → ReLU →
    FC ``head_size`` → ReLU → FC to the state dimension. Trained on whole episodes, ``batch_episodes`` at a time,
    by masked MSE with Adam and truncated backpropagation through time: each batch is run from the episodes'
    start in windows of ``bptt_steps`` with the hidden state carried from window to window, one update per window;
    the weights of the best validation loss are kept (early stopping after ``patience`` epochs without
    improvement).

    Args:
        use_actions: also feed a_t (LSTM+).
        num_layers, hidden_size, dropout, head_size: the network (paper: 8, 32, 0.1, 128).
        learning_rate: Adam step (paper: 0.005).
        batch_episodes: episodes per batch (paper: 16).
        bptt_steps: window of truncated backpropagation (``None``: whole episodes, one update per batch). 100 on
            1000-step episodes makes 10 updates per batch, so 100 epochs give the paper's 1000 epochs' updates.
        max_epochs, patience: training length (paper: 1000 epochs; default here 100, see docs/baselines.md).
        grad_clip: gradient-norm clip per update.
        holdout_fraction: share of episodes held out for early stopping when ``fit`` gets no ``validation``.
        seed, progress, **keys: seeding, a tqdm bar, and the transition keys of ``OODDetector``.

    Fitted attributes: ``net`` (the trained modules), ``history_``, ``validation_loss_``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_ood import LSTMDetector
        >>> obs = torch.randn(4, 50, 3)
        >>> td = TensorDict({"observation": obs, "action": torch.randn(4, 50, 1),
        ...                  "next": {"observation": obs + 0.1}}, [4, 50])
        >>> det = LSTMDetector.fit(td, use_actions=True, num_layers=2, max_epochs=2, progress=False)
        >>> det.init_state(torch.Size([3])).shape  # (h, c) of every layer, per sub-env
        torch.Size([3, 2, 2, 32])
    """

    def __init__(self, use_actions: bool = False, num_layers: int = 8, hidden_size: int = 32, dropout: float = 0.1,
                 head_size: int = 128, learning_rate: float = 0.005, **kwargs):
        super().__init__(use_actions=use_actions, learning_rate=learning_rate, **kwargs)
        for name, value in (("num_layers", num_layers), ("hidden_size", hidden_size), ("head_size", head_size)):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        self.num_layers, self.hidden_size, self.head_size = int(num_layers), int(hidden_size), int(head_size)
        self.dropout = float(dropout)

    @property
    def _state_shape(self) -> tuple[int, ...]:
        return (2, self.num_layers, self.hidden_size)

    def _build_net(self, in_dim: int, out_dim: int) -> None:
        self.net = nn.ModuleDict({
            "lstm": nn.LSTM(in_dim, self.hidden_size, num_layers=self.num_layers, batch_first=True,
                            dropout=self.dropout if self.num_layers > 1 else 0.0),
            "head": nn.Sequential(nn.ReLU(), nn.Linear(self.hidden_size, self.head_size), nn.ReLU(),
                                  nn.Linear(self.head_size, out_dim)),
        })

    def _forward(self, x, state):
        h, c = state.transpose(0, 2).unbind(1)  # [E, 2, L, H] -> [L, 2, E, H] -> h, c [L, E, H]
        out, (h, c) = self.net["lstm"](x, (h.contiguous(), c.contiguous()))
        return self.net["head"](out), torch.stack([h, c], 1).transpose(0, 2)

    def _step_scores(self, out, y):
        return (out - y).square().mean(-1)

    def _loss(self, x, y, mask, progress, state):
        out, state = self._forward(x, state)
        return self._step_scores(out, y)[mask].mean(), state


class RIQNDetector(_SequenceDetector):
    """Recurrent implicit quantile network (Danesh & Fern 2021): predicts quantiles of each step's state change;
    score = mean absolute error of ``n_score_quantiles`` predicted quantiles, over quantiles and dimensions.

    Architecture: FC(d→64) + ReLU → GRUCell 64 → z = h + ReLU(FC 64(h)) → z ⊙ ReLU(Linear(128→64)(cos(π i τ)))
    → FC(64→d). Trained by the quantile-Huber loss (κ = 1) at ``n_train_quantiles`` random τ per step, with
    scheduled sampling: at each step of training an episode feeds, with a probability rising linearly from 0 to
    ``scheduled_sampling`` over the epochs, the model's own prediction of the state (at a random τ) instead of
    the observed one (a window of truncated backpropagation starts from the observed state). Scoring feeds the
    observed states. The score's quantiles are the fixed midpoints
    τ_k = (k + ½)/K (a deterministic stand-in for the paper's 8 random samples, so scores are reproducible and
    online == offline within ``SCORE_TOLERANCE``).

    Args:
        hidden_size, n_cos: GRU width and cosine features (paper: 64, 128).
        n_train_quantiles, n_score_quantiles: τ per step in the loss and in the score (score: paper 8).
        scheduled_sampling: the final probability of feeding back the prediction.
        use_actions: also feed a_t (not in the paper's RIQN, which reads states only).
        learning_rate: Adam step (paper: 1e-3).
        max_epochs: training length (default 50: its step-by-step recurrence costs ~2× an LSTM epoch here).
        **kwargs: ``batch_episodes``, ``patience``, ``grad_clip``, ``holdout_fraction``, ``seed``, ``progress``
            and the transition keys, as for :class:`LSTMDetector`.

    Fitted attributes: ``net``, ``history_``, ``validation_loss_``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_ood import RIQNDetector
        >>> obs = torch.randn(4, 50, 3)
        >>> td = TensorDict({"observation": obs, "action": torch.randn(4, 50, 1),
        ...                  "next": {"observation": obs + 0.1}}, [4, 50])
        >>> det = RIQNDetector.fit(td, max_epochs=2, progress=False)
        >>> det.score(td[:, :10]).shape
        torch.Size([4, 10])
    """

    def __init__(self, hidden_size: int = 64, n_cos: int = 128, n_train_quantiles: int = 8,
                 n_score_quantiles: int = 8, scheduled_sampling: float = 0.5, learning_rate: float = 1e-3,
                 max_epochs: int = 50, **kwargs):
        super().__init__(learning_rate=learning_rate, max_epochs=max_epochs, **kwargs)
        for name, value in (("hidden_size", hidden_size), ("n_cos", n_cos), ("n_train_quantiles", n_train_quantiles),
                            ("n_score_quantiles", n_score_quantiles)):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if not 0.0 <= scheduled_sampling <= 1.0:
            raise ValueError(f"scheduled_sampling must be in [0, 1], got {scheduled_sampling}")
        self.hidden_size, self.n_cos = int(hidden_size), int(n_cos)
        self.n_train_quantiles, self.n_score_quantiles = int(n_train_quantiles), int(n_score_quantiles)
        self.scheduled_sampling = float(scheduled_sampling)

    @property
    def _state_shape(self) -> tuple[int, ...]:
        return (self.hidden_size,)

    def _build_net(self, in_dim: int, out_dim: int) -> None:
        h = self.hidden_size
        self.net = nn.ModuleDict({"encoder": nn.Linear(in_dim, h), "cell": nn.GRUCell(h, h), "skip": nn.Linear(h, h),
                                  "tau": nn.Linear(self.n_cos, h), "out": nn.Linear(h, out_dim)})

    def _cell(self, x_t: torch.Tensor, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step: input [E, in], hidden [E, H] -> (features z [E, H], new hidden)."""
        hidden = self.net["cell"](torch.relu(self.net["encoder"](x_t)), hidden)
        return hidden + torch.relu(self.net["skip"](hidden)), hidden

    def _quantiles(self, z: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """Predicted quantiles [..., Q, d] of the normalised change for features z [..., H] and tau [..., Q]."""
        i = torch.arange(self.n_cos, device=tau.device, dtype=tau.dtype)
        embedding = torch.relu(self.net["tau"](torch.cos(math.pi * i * tau.unsqueeze(-1))))
        return self.net["out"](z.unsqueeze(-2) * embedding)

    def _score_tau(self, device) -> torch.Tensor:
        return (torch.arange(self.n_score_quantiles, device=device) + 0.5) / self.n_score_quantiles

    def _forward(self, x, state):
        features = []
        for t in range(x.shape[1]):
            z, state = self._cell(x[:, t], state)
            features.append(z)
        return torch.stack(features, 1), state

    def _step_scores(self, out, y):
        q = self._quantiles(out, self._score_tau(out.device).expand(*out.shape[:-1], -1))
        return (y.unsqueeze(-2) - q).abs().mean((-1, -2))

    def _sampled_forward(self, x, p_feedback: float, state):
        """Training run with scheduled sampling: the state input at t is, with probability ``p_feedback`` per
        episode and step, the model's prediction s_{t-1} + Δ̂ (at a random τ) instead of the observation."""
        n, steps = x.shape[:2]
        obs_dim = self.delta_mean.numel()
        features, x_t = [], x[:, 0]
        for t in range(steps):
            z, state = self._cell(x_t, state)
            features.append(z)
            if t + 1 == steps:
                break
            observed = x[:, t + 1]
            if p_feedback > 0:
                with torch.no_grad():
                    delta = self._quantiles(z, torch.rand(n, 1, device=x.device))[:, 0]
                    fed = x_t[:, :obs_dim] * self.input_std[:obs_dim] + self.input_mean[:obs_dim]
                    predicted = (fed + delta * self.delta_std + self.delta_mean - self.input_mean[:obs_dim]) \
                        / self.input_std[:obs_dim]
                    feed = torch.rand(n, 1, device=x.device) < p_feedback
                observed = torch.cat([torch.where(feed, predicted, observed[:, :obs_dim]), observed[:, obs_dim:]], -1)
            x_t = observed
        return torch.stack(features, 1), state

    def _loss(self, x, y, mask, progress, state):
        if progress is None:  # validation: teacher forcing, the score's fixed quantiles
            z, state = self._forward(x, state)
            tau = self._score_tau(x.device).expand(*z.shape[:-1], -1)
        else:
            z, state = self._sampled_forward(x, self.scheduled_sampling * progress, state)
            tau = torch.rand(*z.shape[:-1], self.n_train_quantiles, device=x.device)
        u = y.unsqueeze(-2) - self._quantiles(z, tau)  # [E, T, Q, d]
        huber = torch.where(u.abs() <= 1.0, 0.5 * u.square(), u.abs() - 0.5)
        loss = (tau.unsqueeze(-1) - (u.detach() < 0).float()).abs() * huber
        return loss.mean((-1, -2))[mask].mean(), state
