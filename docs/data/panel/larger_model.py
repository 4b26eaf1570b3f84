"""Is the dynamics model what is missing on the high-dimensional panel envs? The panel's (env, policy) pairs refitted
with a larger PEDM on more nominal training episodes, every other episode shared with the source run.

usage: larger_model.py SOURCE_RUN OUT_RUN TRAIN HIDDEN ENV [ENV ...]   (HIDDEN: comma-separated layer widths)

OUT_RUN gets the source run's sizes with ``train`` = TRAIN and ``hidden`` = HIDDEN; its calibration, held-out and
fault episodes are hard links to SOURCE_RUN's (the same seeds, so the same episodes), its nominal training episodes
are collected afresh (the first ones are the source run's: a panel episode's seed is its condition and index), and
every pair's PEDM is fitted on them. Then the source run's detectors are measured on both halves, one line per pair.
Compare the two runs with ``torchrl-ood panel --out RUN --export-only --export FILE``-style rows (``result_rows``).
"""
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
import torch  # noqa: E402

from torchrl_ood.benchmark.panel_cells import NOMINAL, PanelConfig, check_run_dir, pair_job  # noqa: E402

DETECTORS = ["monitor", "PEDM per-step", "PEDM + CUSUM", "KNN+"]
torch.set_num_threads(1)


def link_episodes(source: Path, out: Path, env: str, policy: str) -> None:
    """Hard-link every stored episode file of (env, policy) except the nominal training episodes."""
    target = out / "episodes" / env / policy
    target.mkdir(parents=True, exist_ok=True)
    for path in (source / "episodes" / env / policy).glob("*.pt"):
        if path.stem != NOMINAL[0] and not (target / path.name).exists():
            os.link(path, target / path.name)


def main(source: str, out: str, train: int, hidden: list[int], envs: list[str]) -> None:
    source, out = Path(source), Path(out)
    sizes = json.loads((source / "config.json").read_text())
    config = PanelConfig(envs=envs, **{**sizes, "train": train, "hidden": hidden})
    check_run_dir(out, config)
    pairs = sorted((p.parent.name, p.name) for p in (source / "episodes").glob("*/*") if p.parent.name in envs)
    for env, policy in pairs:
        link_episodes(source, out, env, policy)
        pair_job(config.to_json(), str(out), env, policy, DETECTORS, verbose=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), [int(w) for w in sys.argv[4].split(",")], sys.argv[5:])
