"""Which panel cells are visible to a whole-vector detector? The oracle again, its per-step effect reduced over the
observation dimensions by the root mean square instead of the maximum.

usage: visibility_rules.py RUN_DIR FILE [ENV ...]   (RUN_DIR: a ``torchrl-ood panel --out`` run with its oracle)

The panel's rule (``reduce="max"``) calls a step visible when *one* dimension changes by more than that dimension's
nominal PEDM residual spread; in an env of a hundred or more dimensions that is an upper bound on what a detector of
the whole residual vector can see. The root mean square (``reduce="rms"``: the effect's size on the scale of PEDM's
per-step score) is the lower bound. Each stored cell's first oracle episodes (the same seeds, spreads and nominal
copies as the stored rows) are rolled again and reduced both ways; FILE (``docs/data/panel-visibility-rules.json``,
rendered into docs/panel.md by ``torchrl-ood docs-pages`` beside the detector rows of the panel file it names)
holds both per cell, and per pair the PEDM's **nominal prediction error**: the median over observation dimensions of
its residual spread over the spread of the step change s' - s, on the pair's held-out nominal episodes (1: the
model explains none of the nominal motion).
Resumable: cells already in FILE are kept.
"""
import datetime
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
import torch  # noqa: E402

from torchrl_ood.benchmark.panel_cells import PanelConfig, _Pair  # noqa: E402
from torchrl_ood.benchmark.panel_visibility import EPISODES, cell_visibility, visibility_rows  # noqa: E402
from torchrl_ood.detectors.pedm import PEDM  # noqa: E402
from torchrl_ood.oracle import nominal_copy, residual_spread, step_change_spread  # noqa: E402
from torchrl_ood.provenance import provenance  # noqa: E402

PANEL_FILE = "panel-100.json"  # in docs/data: the panel data file whose detector rows the page shows
torch.set_num_threads(1)


def main(run: str, target: str, envs: list[str]) -> None:
    run, path = Path(run), Path(target)
    config = PanelConfig(**json.loads((run / "config.json").read_text()))
    stored = json.loads(path.read_text()) if path.exists() else {"cells": [], "prediction_error": []}
    done = {(c["env"], c["policy"], c["cell"]) for c in stored["cells"]}
    pairs = sorted((p.parent.name, p.stem) for p in (run / "visibility").glob("*/*.json")
                   if not envs or p.parent.name in envs)
    started = time.time()
    errors = []
    for env, policy in pairs:
        pair = _Pair(config, str(run), env, policy)
        test = pair.load("nominal-test")["data"]
        spread = residual_spread(PEDM.load(pair.model), test)
        errors.append({"env": env, "policy": policy, "error": prediction_error(spread, step_change_spread(test))})
        rows = [r for r in visibility_rows(str(run), env, policy) if (env, policy, r["cell"]) not in done]
        if not rows:
            continue
        obs_std, copy = pair.observation_std(), nominal_copy(pair.nominal_env())
        for row in rows:
            seeds = pair.load(row["cell"])["seeds"][:EPISODES]
            rms = cell_visibility(pair, row["cell"], seeds, obs_std, spread, copy, reduce="rms")
            stored["cells"].append({"env": env, "policy": policy, "cell": row["cell"],
                                    "visibility_max": row["visibility"], "visibility_rms": rms["visibility"],
                                    "scaled_effect_rms": rms["scaled_effect"]})
        print(f"{env}/{policy}: {len(rows)} cells, {time.time() - started:.0f} s so far", flush=True)
        write(stored, path, run, target, envs, config)
    stored["prediction_error"] = errors
    write(stored, path, run, target, envs, config)


def prediction_error(residual: torch.Tensor, motion: torch.Tensor) -> float:
    """Median over the dimensions that move in nominal data (step-change spread above 1e-9) of the residual
    spread over the step-change spread; a dimension that never moves (a contact force that stays 0) has none.

    Example:
        >>> prediction_error(torch.tensor([0.1, 0.4, 0.2, 0.0]), torch.tensor([1.0, 1.0, 1.0, 0.0]))
        0.2
    """
    moving = motion > 1e-9
    return round(float((residual[moving] / motion[moving]).median()), 4) if moving.any() else float("nan")


def write(stored: dict, path: Path, run: Path, target: str, envs: list[str], config: PanelConfig) -> None:
    stored.update({
        "command": f"python docs/data/panel/visibility_rules.py {run} {target} {' '.join(envs)}",
        "machine": "2-core AMD EPYC, 1 torch thread", "date": datetime.date.today().isoformat(),
        "config": {**config.sizes(), "episodes": EPISODES, "panel_file": PANEL_FILE},
        "seeds": "the stored oracle cells' (the first episodes' seeds of each panel cell)", "policies": {},
        "renderer": "torchrl_ood.apps.panel_report:render_visibility_rules", "provenance": provenance(),
    })
    path.write_text(json.dumps(stored, indent=1) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
