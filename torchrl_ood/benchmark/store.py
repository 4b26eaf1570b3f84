"""The run directory: collected episodes, fitted models and one JSON file per finished result cell.

Every file is written to a temporary name in its folder and moved into place (``os.replace``), so an interrupted
run leaves either the whole file or none, and a rerun skips exactly what is already there::

    OUT/config.json                               the run's BenchmarkConfig
    OUT/episodes/TASK/CONDITION.pt                episodes of one condition (nominal-fit, nominal, cell keys)
    OUT/episodes/TASK/CONDITION.policy.json       the SHA-256 of the policy that ran them
    OUT/models/TASK/FIT_KEY.safetensors           fitted detectors
    OUT/cells/TASK/DETECTOR/CELL.json             metrics of one (task, cell, detector), with the config
    OUT/artifacts/NAME.json                       data behind a plot (Fig. 1)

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
import secrets
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase


def _atomic_write(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # not mkstemp: its private 0o600 would carry over to the result files through os.replace
    tmp = str(path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp")
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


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
        _atomic_write(self.root / relative, lambda tmp: Path(tmp).write_text(json.dumps(payload, indent=1)))

    def read_json(self, relative: str) -> dict | None:
        path = self.root / relative
        return json.loads(path.read_text()) if path.exists() else None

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
        return self.root / "episodes" / task / f"{condition}.pt"

    def write_episodes(self, task: str, condition: str, episodes: TensorDictBase, seeds: list[int]) -> None:
        """Store a flat batch of episodes (with ``("collector", "traj_ids")``) and the env seed of each episode."""
        payload = {"data": episodes.to_dict(), "batch": episodes.numel(), "seeds": list(seeds)}
        _atomic_write(self.episodes_path(task, condition), lambda tmp: torch.save(payload, tmp))

    def read_episodes(self, task: str, condition: str) -> tuple[TensorDictBase, list[int]]:
        payload = torch.load(self.episodes_path(task, condition), weights_only=True)
        return TensorDict(payload["data"], batch_size=[payload["batch"]]), payload["seeds"]

    # ------------------------------------------------------------------------------------------ models
    def model_path(self, task: str, fit_key: str) -> Path:
        return self.root / "models" / task / f"{fit_key}.safetensors"

    def save_model(self, task: str, fit_key: str, detector) -> None:
        _atomic_write(self.model_path(task, fit_key), detector.save)
