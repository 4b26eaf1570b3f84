"""An episode-level baseline in the spirit of DEEDEE (Aljaafari et al., arXiv 2510.21638, "DEEDEE: Fast and Scalable
Out-of-Distribution Dynamics Detection"): an episode-so-far mean and an RBF similarity to nominal summaries.

DEEDEE summarises a whole episode by its mean and an RBF kernel similarity to a training summary. This detector is
the causal, per-step form of that idea (our construction, not DEEDEE's code): with z_t the state s_{t+1} of
transition t, z-scored by the nominal mean and standard deviation of each dimension,

- global term: the running mean m_t = mean(z_0..z_t) of the episode so far, compared with the running means of the
  nominal training episodes at the same step: g_t = mean_d ((m_t - mu_t) / sigma_t)^2;
- local term: the RBF similarity of z_t to a summary of nominal states (``bank_size`` of them, drawn at fit),
  l_t = -log mean_k exp(-||z_t - c_k||^2 / (2 h^2 D)), h^2 the median squared distance between bank states / D;

score_t = g_t / mean(g) + l_t / mean(l), each term divided by its nominal mean so that neither dominates by units.
Steps past the longest nominal episode use its last step's mu / sigma. Online, each sub-env carries its running
sum and step count (reset with the episode), so the online scores equal the offline ones; the cost is O(bank_size x
D) per step.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_ood.detectors.episode_mean_rbf import EpisodeMeanRBF
    >>> obs = torch.randn(8, 40, 3)
    >>> td = TensorDict({"observation": obs, "action": torch.zeros(8, 40, 1), "next": {"observation": obs}}, [8, 40])
    >>> det = EpisodeMeanRBF.fit(td)
    >>> shifted = td.clone(); shifted["next", "observation"] += 1.0
    >>> bool(det.score(shifted).mean() > det.score(td).mean())
    True
"""
from __future__ import annotations

import torch

from torchrl_ood.data import Transitions, episode_steps
from torchrl_ood.detectors.base import OODDetector

_FITTED = ("center_", "scale_", "location_", "spread_", "bank_", "bandwidth_", "term_means_")


class EpisodeMeanRBF(OODDetector):
    """Episode-so-far mean against nominal running means, plus an RBF similarity of the state to nominal states.

    Args:
        bank_size: nominal states kept as the local summary (drawn uniformly at fit).
        seed: seeds the draw of the bank.
        **keys: the transition keys of :class:`~torchrl_ood.detectors.base.OODDetector`.

    Fitted attributes: ``center_``, ``scale_`` (z-scoring), ``location_`` / ``spread_`` [T, D] (nominal running
    means per step), ``bank_`` [K, D], ``bandwidth_``, ``term_means_`` [2].

    Example:
        >>> import torch
        >>> from torchrl_ood.detectors.episode_mean_rbf import EpisodeMeanRBF
        >>> EpisodeMeanRBF(bank_size=64).bank_size
        64
    """

    sequential = True

    def __init__(self, bank_size: int = 256, seed: int = 0, **keys):
        super().__init__(**keys)
        if int(bank_size) < 2:
            raise ValueError(f"bank_size must be >= 2, got {bank_size}")
        self.bank_size, self.seed = int(bank_size), int(seed)
        for name in _FITTED:
            self.register_buffer(name, None)

    def _z(self, x: torch.Tensor) -> torch.Tensor:
        return (x.double() - self.center_) / self.scale_

    def _running_means(self, data: Transitions) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(running mean of z per row [N, D], z [N, D], step of each row [N]) for time-ordered episodes."""
        z = self._z(data.next_observation.cpu())
        episode, step = episode_steps(data.episode.cpu())
        padded = torch.zeros(int(episode.max()) + 1, int(step.max()) + 1, z.shape[-1], dtype=torch.float64)
        padded[episode, step] = z
        sums = padded.cumsum(1)[episode, step]
        return sums / (step + 1).unsqueeze(-1).double(), z, step

    def _fit(self, train: Transitions, validation: Transitions | None) -> None:
        x = train.next_observation.double()
        self.center_ = x.mean(0)
        std = x.std(0) if len(x) > 1 else torch.ones(x.shape[1], dtype=torch.float64)
        self.scale_ = torch.where(std < 1e-6, torch.ones_like(std), std)
        means, z, step = self._running_means(train)
        length = int(step.max()) + 1
        count = torch.bincount(step, minlength=length).double()
        total = torch.zeros(length, z.shape[1], dtype=torch.float64).index_add_(0, step, means)
        location = total / count.unsqueeze(-1)
        var = torch.zeros_like(total).index_add_(0, step, (means - location[step]).square())
        var = var / (count - 1).clamp_min(1).unsqueeze(-1)
        self.location_, self.spread_ = location, var.sqrt().clamp_min(1e-3)
        generator = torch.Generator().manual_seed(self.seed)
        pick = torch.randperm(len(z), generator=generator)[: self.bank_size]
        self.bank_ = z[pick]
        distances = torch.cdist(self.bank_, self.bank_).square()
        off_diagonal = distances[~torch.eye(len(pick), dtype=torch.bool)]
        self.bandwidth_ = (off_diagonal.median() / z.shape[1]).clamp_min(1e-6).reshape(1)
        self.term_means_ = torch.ones(2, dtype=torch.float64)
        terms = self._terms(means, z, step)
        self.term_means_ = terms.mean(0).clamp_min(1e-12)

    def _terms(self, means: torch.Tensor, z: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        """[N, 2]: the global term g and the local term l (divided by their nominal means)."""
        index = step.clamp_max(len(self.location_) - 1)
        g = ((means - self.location_[index]) / self.spread_[index]).square().mean(-1)
        d2 = torch.cdist(z, self.bank_).square() / (2 * self.bandwidth_ * z.shape[1])
        local = -(torch.logsumexp(-d2, -1) - torch.log(torch.tensor(float(len(self.bank_)), dtype=torch.float64)))
        return torch.stack([g, local], -1) / self.term_means_

    def _score(self, data: Transitions) -> torch.Tensor:
        means, z, step = self._running_means(data)
        return self._terms(means, z, step).sum(-1)

    # ----------------------------------------------------------------------------------------- online
    def init_state(self, batch_shape: torch.Size):
        """(running sum of z [*batch, D], steps taken [*batch])."""
        self._require_fitted()
        return (torch.zeros(*batch_shape, self.observation_dim_, dtype=torch.float64),
                torch.zeros(batch_shape, dtype=torch.long))

    def reset_state(self, state, mask: torch.Tensor | None):
        total, count = state
        if mask is None:
            return torch.zeros_like(total), torch.zeros_like(count)
        mask = mask.reshape(count.shape).cpu()
        return total.masked_fill(mask.unsqueeze(-1), 0.0), count.masked_fill(mask, 0)

    def _score_step(self, data: Transitions, state):
        n = len(data)
        if state is None:
            state = self.init_state(torch.Size([n]))
        total, count = state
        shapes = total.shape, count.shape
        z = self._z(data.next_observation.cpu())
        total, count = total.reshape(n, -1) + z, count.reshape(n) + 1
        scores = self._terms(total / count.unsqueeze(-1).double(), z, count - 1).sum(-1)
        return scores, (total.reshape(shapes[0]), count.reshape(shapes[1]))

    def _load_state_tensors(self, tensors):
        names = _FITTED
        missing = [n for n in names if n not in tensors]
        if missing or set(tensors) - set(names):
            raise KeyError(f"expected tensors {names}, got {sorted(tensors)}")
        for name in names:
            setattr(self, name, tensors[name].double())
