"""The run directory: collected episodes, fitted models and one JSON file per finished result cell.

Every file is written to a temporary name in its folder and moved into place (:mod:`torchrl_ood.checkpoint`), so
an interrupted run leaves either the whole file or none, and a rerun skips exactly what is already there.
Episodes and models are checksummed safetensors files; the ``CONDITION.pt`` episode files of earlier versions
(``torch.save``) are still read, without unpickling anything but tensors::

    OUT/config.json                               the run's BenchmarkConfig
    OUT/episodes/TASK/CONDITION.safetensors       episodes of one condition (nominal-fit, nominal, cell keys)
    OUT/episodes/TASK/CONDITION.policy.json       the SHA-256 of the policy that ran them
    OUT/models/TASK/FIT_KEY.safetensors           fitted detectors
    OUT/cells/TASK/DETECTOR/CELL.json             metrics of one (task, cell, detector), with the config
    OUT/artifacts/NAME.json                       data behind a plot (Fig. 1)
    OUT/timing.jsonl                              one line per invocation: its start (UTC), wall time per phase,
                                                  load, machine

Example:
    >>> import tempfile
    >>> from torchrl_ood.benchmark.store import RunStore
    >>> store = RunStore(tempfile.mkdtemp())
    >>> store.write_cell("cartpole", "PEDM", "force-severe", {"auroc": 0.9})
    >>> store.has_cell("cartpole", "PEDM", "force-severe"), store.cells()[0]["auroc"]
    (True, 0.9)
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from tensordict import TensorDict, TensorDictBase

from torchrl_ood.checkpoint import CheckpointError, atomic_path, load_legacy_torch, load_state, save_state

EPISODES_KIND = "benchmark-episodes"


class RunStore:
    """Reads and atomically writes the files of one benchmark run under ``root`` (see the module docstring).

    Example:
        >>> import tempfile
        >>> from torchrl_ood.benchmark.store import RunStore
        >>> store = RunStore(tempfile.mkdtemp())
        >>> store.write_json("config.json", {"episodes": 2})
        >>> store.read_json("config.json"), store.read_json("missing.json")
        ({'episodes': 2}, None)
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    # ------------------------------------------------------------------------------------------ json
    def write_json(self, relative: str, payload: dict) -> None:
        """Write ``payload`` as JSON to ``root/relative`` atomically."""
        with atomic_path(self.root / relative) as tmp:
            tmp.write_text(json.dumps(payload, indent=1))

    def read_json(self, relative: str) -> dict | None:
        path = self.root / relative
        return json.loads(path.read_text()) if path.exists() else None

    def runs(self) -> list[dict]:
        """One record per invocation of the run (``timing.jsonl``): its start (``started_utc``, from the runs that
        record it), phases' wall times, load, machine, versions."""
        path = self.root / "timing.jsonl"
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []

    # ------------------------------------------------------------------------------------------ cells
    @staticmethod
    def _cell_path(task: str, detector: str, cell: str) -> str:
        return f"cells/{task}/{detector}/{cell}.json"

    def has_cell(self, task: str, detector: str, cell: str) -> bool:
        return (self.root / self._cell_path(task, detector, cell)).exists()

    def write_cell(self, task: str, detector: str, cell: str, result: dict) -> None:
        self.write_json(self._cell_path(task, detector, cell), result)

    def cells(self) -> list[dict]:
        """Every finished cell's result, in a stable order."""
        return [json.loads(p.read_text()) for p in sorted((self.root / "cells").glob("*/*/*.json"))]

    # ------------------------------------------------------------------------------------------ episodes
    def episodes_path(self, task: str, condition: str) -> Path:
        return self.root / "episodes" / task / f"{condition}.safetensors"

    def has_episodes(self, task: str, condition: str) -> bool:
        """Whether the condition's episodes are stored (in this version's file or an earlier version's ``.pt``)."""
        path = self.episodes_path(task, condition)
        return path.exists() or path.with_suffix(".pt").exists()

    def write_episodes(self, task: str, condition: str, episodes: TensorDictBase, seeds: list[int]) -> None:
        """Store a flat batch of episodes (with ``("collector", "traj_ids")``) and the env seed of each episode."""
        payload = {"data": episodes.to_dict(), "batch": episodes.numel(), "seeds": [int(s) for s in seeds]}
        save_state(self.episodes_path(task, condition), payload, kind=EPISODES_KIND)

    def read_episodes(self, task: str, condition: str) -> tuple[TensorDictBase, list[int]]:
        """The stored episodes and their seeds; :class:`~torchrl_ood.checkpoint.CheckpointError` for a bad file."""
        path = self.episodes_path(task, condition)
        legacy = path.with_suffix(".pt")
        if not path.exists() and legacy.exists():
            path, payload = legacy, load_legacy_torch(legacy)
        else:
            payload = load_state(path, kind=EPISODES_KIND)
        try:
            return TensorDict(payload["data"], batch_size=[payload["batch"]]), list(payload["seeds"])
        except (KeyError, TypeError, RuntimeError) as e:
            raise CheckpointError(f"{path}: not a file of stored episodes: {e}") from None

    # ------------------------------------------------------------------------------------------ models
    def model_path(self, task: str, fit_key: str) -> Path:
        return self.root / "models" / task / f"{fit_key}.safetensors"

    def save_model(self, task: str, fit_key: str, detector) -> None:
        detector.save(self.model_path(task, fit_key))
