"""Is the dynamics model what is missing on the high-dimensional panel envs? The panel's (env, policy) pairs refitted
with a larger PEDM on more nominal training episodes, every other episode shared with the source run.

usage: larger_model.py SOURCE_RUN OUT_RUN TRAIN HIDDEN ENV [ENV ...]   (HIDDEN: comma-separated layer widths)
       larger_model.py --export FILE SOURCE_RUN OUT_RUN ENV [ENV ...]

OUT_RUN gets the source run's sizes with ``train`` = TRAIN and ``hidden`` = HIDDEN; its calibration, held-out and
fault episodes are hard links to SOURCE_RUN's (the same seeds, so the same episodes), its nominal training episodes
are collected afresh (the first ones are the source run's: a panel episode's seed is its condition and index), and
every pair's PEDM is fitted on them. Then the source run's detectors are measured on both halves, one line per pair.

``--export FILE`` writes both runs' rows for ENV's pairs as a docs data file (``docs/data/panel-model-size.json``,
rendered into docs/panel.md by ``torchrl-ood docs-pages``) with each PEDM's **nominal prediction error**: per
(env, policy, run), the median over observation dimensions of the PEDM's residual standard deviation over the
standard deviation of the step change s' - s, both on the pair's held-out nominal episodes (1: the model explains
none of the nominal motion; 0: all of it). The cells' visibility comes from the source run's panel data file.
"""
import datetime
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
import torch  # noqa: E402

from torchrl_ood.benchmark.panel_cells import NOMINAL, PanelConfig, _Pair, check_run_dir, pair_job, result_rows  # noqa: E402,E501
from torchrl_ood.oracle import residual_spread, step_change_spread  # noqa: E402
from torchrl_ood.provenance import provenance  # noqa: E402
from visibility_rules import prediction_error  # noqa: E402  (docs/data/panel/, next to this script)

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


def pair_prediction_error(run: Path, env: str, policy: str) -> float:
    """The pair's PEDM prediction error on its held-out nominal episodes (see ``visibility_rules.prediction_error``)."""
    pair = _Pair(PanelConfig(**json.loads((run / "config.json").read_text())), str(run), env, policy)
    test = pair.load(NOMINAL[2])["data"]
    return prediction_error(residual_spread(pair.pedm(None), test), step_change_spread(test))


def export(target: str, source: str, out: str, envs: list[str], panel_file: str = "docs/data/panel-100.json") -> None:
    runs = {"panel": Path(source), "larger": Path(out)}
    pairs = sorted((p.parent.name, p.name) for p in runs["larger"].glob("results/*/*") if p.parent.name in envs)
    sizes = {label: json.loads((run / "config.json").read_text()) for label, run in runs.items()}
    panel = json.loads(Path(panel_file).read_text())
    data = {"command": f"python docs/data/panel/larger_model.py {source} {out} {sizes['larger']['train']} "
                       f"{','.join(map(str, sizes['larger']['hidden']))} {' '.join(envs)}, then the same with "
                       f"--export {target} {source} {out} {' '.join(envs)}",
            "machine": "2-core AMD EPYC, 1 torch thread", "date": datetime.date.today().isoformat(),
            "config": {"runs": sizes, "envs": envs, "detectors": DETECTORS},
            "seeds": "the panel's (torchrl-ood panel): episode seeds crc32 of (env, policy, condition, index); "
                     "PEDM, split and detector seed 0",
            "policies": {}, "renderer": "torchrl_ood.apps.panel_report:render_model_size", "provenance": provenance(),
            "detectors": DETECTORS,
            "rows": [{**row, "run": label} for label, run in runs.items() for env, policy in pairs
                     for row in result_rows(str(run), env, policy, DETECTORS)],
            "prediction_error": [{"env": env, "policy": policy, "run": label,
                                  "error": pair_prediction_error(run, env, policy)}
                                 for label, run in runs.items() for env, policy in pairs],
            "visibility": [v for v in panel["visibility"] if v["env"] in envs],
            "visibility_threshold": panel["visibility_threshold"], "visibility_source": panel_file}
    Path(target).write_text(json.dumps(data, indent=1) + "\n")


if __name__ == "__main__":
    args = sys.argv[1:]
    if args[0] == "--export":
        export(args[1], args[2], args[3], args[4:])
    else:
        main(args[0], args[1], int(args[2]), [int(w) for w in args[3].split(",")], args[4:])
