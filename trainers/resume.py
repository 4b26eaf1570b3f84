"""Checkpoint and resume a TD3 run: the complete training state (networks, targets, optimizers, replay contents,
counters, evaluations, RNG) in ``<out_dir>/checkpoint.safetensors``, and reading it (or an earlier version's
``checkpoint.pt``) back into a new run.

``run`` below is the training loop's session object (:func:`torchrl_ood.trainers.td3.train` builds it): these
functions read and set its TorchRL parts and counters by attribute.

Example:
    >>> import tempfile
    >>> find_checkpoint(tempfile.mkdtemp()) is None  # nothing to resume from
    True
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer

from torchrl_ood.checkpoint import CheckpointError, load_legacy_torch, load_state, save_state

__all__ = ["CHECKPOINT_NAME", "LEGACY_CHECKPOINT_NAME", "TRAINING_KIND", "find_checkpoint", "load_checkpoint",
           "restore", "save_checkpoint"]

TRAINING_KIND = "td3-training"
CHECKPOINT_NAME = "checkpoint.safetensors"
LEGACY_CHECKPOINT_NAME = "checkpoint.pt"  # torch.save, written before issue 21: read to resume, never written


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Load a training checkpoint: ``checkpoint.safetensors``, or the ``checkpoint.pt`` of earlier versions.

    Neither executes pickle code: the first is a safetensors state file (:func:`torchrl_ood.checkpoint.load_state`),
    the second is read with ``torch.load(weights_only=True)`` (its SHA-256 trailer checked where present) and
    returned in the same layout. Raises :class:`torchrl_ood.checkpoint.CheckpointError` for a missing, truncated,
    modified or foreign file.

    Example:
        >>> load_checkpoint("/nonexistent/checkpoint.safetensors")
        Traceback (most recent call last):
        ...
        torchrl_ood.checkpoint.CheckpointError: /nonexistent/checkpoint.safetensors: no such checkpoint file
    """
    path = Path(path)
    if path.suffix != ".pt":
        return load_state(path, kind=TRAINING_KIND)
    state = load_legacy_torch(path)
    if not isinstance(state, dict) or state.get("kind") != TRAINING_KIND:
        raise CheckpointError(f"{path}: not a torchrl-ood TD3 training checkpoint")
    state = {k: v for k, v in state.items() if k != "kind"}
    if isinstance(state.get("config"), str):
        state["config"] = json.loads(state["config"])
    if isinstance(state.get("evals"), torch.Tensor):  # rows (frames, mean, std) in a float64 tensor
        state["evals"] = [{"frames": int(f), "mean": m, "std": s} for f, m, s in state["evals"].tolist()]
    return state


def find_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """The checkpoint a resumed run in ``run_dir`` continues from: ``checkpoint.safetensors``, else an earlier
    version's ``checkpoint.pt``, else None."""
    run_dir = Path(run_dir)
    return next((run_dir / n for n in (CHECKPOINT_NAME, LEGACY_CHECKPOINT_NAME) if (run_dir / n).is_file()), None)


def _buffer_state(rb: TensorDictReplayBuffer) -> dict[str, torch.Tensor] | None:
    n = len(rb)
    if n == 0:
        return None
    data = rb.storage[:n]
    capacity = rb.storage.max_size
    if n == capacity:  # ring buffer full: put the oldest first so re-inserting keeps the write order
        cursor = int(getattr(rb.writer, "_cursor", 0)) % capacity
        data = torch.cat([data[cursor:], data[:cursor]]) if cursor else data
    flat = data.flatten_keys("|")
    # clone: a slice of the lazily allocated storage is a view of the whole capacity
    return {k: v.clone() for k, v in flat.items()}


def _restore_buffer(rb: TensorDictReplayBuffer, state: dict[str, torch.Tensor] | None) -> None:
    if not state:
        return
    n = next(iter(state.values())).shape[0]
    td = TensorDict(dict(state), batch_size=[n]).unflatten_keys("|")
    rb.extend(td)


def restore(run, state: dict) -> None:
    """Put a checkpoint's networks, optimizer moments, replay contents, counters, evaluations and RNG into ``run``."""
    run.loss.load_state_dict(state["loss"])
    run.actor_opt.load_state_dict(state["actor_opt"])
    run.critic_opt.load_state_dict(state["critic_opt"])
    _restore_buffer(run.rb, state["buffer"])
    run.updates, run.episodes = int(state["updates"]), int(state["episodes"])
    run.wall_before = float(state["wall_time_s"])
    run.best_return, run.best_frames = float(state["best_return"]), int(state["best_frames"])
    run.best_actor = state["best_actor"] or None
    run.evals = [dict(e) for e in state["evals"]]
    torch.set_rng_state(state["torch_rng"])


def save_checkpoint(run) -> None:
    """Write ``run``'s complete training state to ``checkpoint.safetensors`` (atomically); a superseded legacy
    ``checkpoint.pt`` is removed once the new file is in place, so a later resume cannot pick it."""
    save_state(run.run_dir / CHECKPOINT_NAME, {
        "config": run.cfg.to_dict(), "frames": run.frames, "updates": run.updates, "episodes": run.episodes,
        "wall_time_s": run.wall(), "loss": run.loss.state_dict(), "actor_opt": run.actor_opt.state_dict(),
        "critic_opt": run.critic_opt.state_dict(), "buffer": _buffer_state(run.rb), "best_return": run.best_return,
        "best_frames": run.best_frames, "best_actor": run.best_actor or {}, "torch_rng": torch.get_rng_state(),
        "evals": run.evals,
    }, kind=TRAINING_KIND)
    (run.run_dir / LEGACY_CHECKPOINT_NAME).unlink(missing_ok=True)
