"""What every neural detector's fit shares: its device, normalisation statistics, early stopping, best weights.

:func:`standardisation` gives the per-column mean and a guarded standard deviation (a constant column keeps unit
scale, so z-scoring never divides by ~0). :func:`train_epochs` runs the epoch loop of a model: one training
epoch and one validation per round, stopping when the validation loss has not improved by a relative
``min_improvement`` for ``patience`` epochs, and restoring the weights of the best validation loss — per
ensemble member when the loss has one entry per member (the members' weights are stacked on dimension 0).

Example:
    >>> import torch
    >>> from torchrl_ood.detectors.training import standardisation, train_epochs
    >>> x = torch.randn(64, 2) * 3 + 1; y = x @ torch.tensor([[1.0], [-2.0]])
    >>> mean, std = standardisation(x)
    >>> net = torch.nn.Linear(2, 1); opt = torch.optim.Adam(net.parameters(), lr=0.05)
    >>> def epoch(i):
    ...     loss = (net((x - mean) / std) - y).square().mean()
    ...     opt.zero_grad(); loss.backward(); opt.step()
    ...     return loss.item()
    >>> history, best = train_epochs(net, epoch, lambda: (net((x - mean) / std) - y).square().mean().item(),
    ...                              max_epochs=500, patience=5, progress=False)
    >>> len(history) < 500 and best == min(h["val_loss"] for h in history)
    True
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import nn
from tqdm.auto import tqdm


def fit_device(detector: nn.Module) -> torch.device:
    """The device a detector was moved to before ``fit`` (its ``_device`` buffer), where ``fit`` trains it.

    Raises ``ValueError`` for a floating dtype other than float32 (detectors train and score in float32).
    """
    anchor = detector.get_buffer("_device")
    if anchor.dtype != torch.float32:
        raise ValueError(f"{type(detector).__name__} trains and scores in float32, but was converted to "
                         f"{anchor.dtype} before fit: move it with .to(device) only")
    return anchor.device


def guarded_std(x: torch.Tensor) -> torch.Tensor:
    """Per-column std of ``x`` [N, D] with constant (or near-constant, < 1e-6) columns, or a single row, mapped to 1."""
    std = x.std(0) if x.shape[0] > 1 else torch.ones(x.shape[1], dtype=x.dtype)
    return torch.where(std < 1e-6, torch.ones_like(std), std)


def standardisation(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mean, guarded std)`` of the columns of ``x`` [N, D]: z-score with ``(x - mean) / std``."""
    return x.mean(0), guarded_std(x)


class EarlyStopping:
    """Patience on a validation loss (one value, or one per ensemble member) and the best weights of ``module``.

    A loss improves when it is below ``best * (1 - min_improvement)``; per member, each member's slice (dimension 0
    of every tensor of ``module.state_dict()``) is kept from its own best epoch. Training should stop once no
    entry improved for ``patience`` consecutive epochs.

    Example:
        >>> import torch
        >>> from torchrl_ood.detectors.training import EarlyStopping
        >>> net = torch.nn.Linear(1, 1)
        >>> stop = EarlyStopping(net, patience=2)
        >>> [stop.step(loss) for loss in (1.0, 0.5, 0.6, 0.7)], stop.best
        ([False, False, False, True], 0.5)
    """

    def __init__(self, module: nn.Module, patience: int, min_improvement: float = 1e-4):
        self.module, self.patience, self.min_improvement = module, int(patience), float(min_improvement)
        self.best_state = {k: v.detach().clone() for k, v in module.state_dict().items()}
        self._best: torch.Tensor | None = None
        self.stale = 0

    @property
    def best(self) -> float | list[float]:
        """The best validation loss so far (a list with one per member for a per-member loss)."""
        return float("inf") if self._best is None else self._best.tolist()

    def step(self, loss: float | torch.Tensor) -> bool:
        """Record one epoch's validation loss; keep the improved weights; return True when training should stop."""
        loss = torch.as_tensor(loss).detach().cpu()
        best = torch.full_like(loss, float("inf")) if self._best is None else self._best
        improved = loss < best * (1 - self.min_improvement)
        if improved.any():
            self.stale = 0
            self._best = torch.where(improved, loss, best)
            with torch.no_grad():
                for name, tensor in self.module.state_dict().items():
                    if improved.dim():
                        self.best_state[name][improved] = tensor[improved]
                    else:
                        self.best_state[name].copy_(tensor)
        else:
            self._best = best
            self.stale += 1
        return self.stale >= self.patience

    def restore(self) -> None:
        """Load the best weights into ``module``."""
        self.module.load_state_dict(self.best_state)


def train_epochs(module: nn.Module, train_epoch: Callable[[int], float], validate: Callable[[], float | torch.Tensor],
                 max_epochs: int, patience: int, min_improvement: float = 1e-4, desc: str = "fit",
                 progress: bool = True, val_name: str = "val_loss") -> tuple[list[dict], float | list[float]]:
    """Train ``module`` for up to ``max_epochs`` with early stopping; leave it in eval mode with its best weights.

    ``train_epoch(epoch)`` runs one epoch (in train mode) and returns its mean training loss; ``validate()`` (eval
    mode, no gradient) returns the validation loss, one value or a tensor [members]. Returns the history (one
    ``{"epoch", "train_loss", val_name}`` per epoch) and the best validation loss (see :class:`EarlyStopping`).
    """
    stopper = EarlyStopping(module, patience, min_improvement)
    history: list[dict] = []
    bar = tqdm(range(max_epochs), desc=desc, disable=not progress, leave=False)
    for epoch in bar:
        module.train()
        train_loss = train_epoch(epoch)
        module.eval()
        with torch.no_grad():
            val_loss = validate()
        val = val_loss.tolist() if isinstance(val_loss, torch.Tensor) else float(val_loss)
        history.append({"epoch": epoch, "train_loss": train_loss, val_name: val})
        bar.set_postfix(loss=f"{train_loss:.4f}", val=f"{float(torch.as_tensor(val).mean()):.4f}")
        if stopper.step(val_loss):
            break
    stopper.restore()
    module.eval()
    return history, stopper.best
