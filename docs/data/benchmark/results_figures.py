"""Write docs/data/results-figures.json: the metadata of the results page's Figs. 1-4 block (the figures are drawn
from the records by `torchrl-ood docs-pages`, torchrl_ood.apps.paper_figures). usage: results_figures.py DATA_DIR
(the records of the paper's figure tasks, Pusher / HalfCheetah / Reacher, must be in DATA_DIR/benchmark/; Pusher's
with its `fig1` artifact: `torchrl-ood benchmark --out RUN --export DATA_DIR`)."""
import json, sys
from pathlib import Path
data = Path(sys.argv[1])
figures = {"1": "pusher", "2": "halfcheetah", "3": "reacher3d", "4": "reacher3d"}  # reacher3d: the paper's own arm
records = {t: json.loads((data / "benchmark" / f"{t}.json").read_text()) for t in dict.fromkeys(figures.values())}
paper = {
    "1": "one Pusher episode with a force on the arm from step 50: each particle's prediction error. The paper "
         "describes most particles' errors as near zero before the force and rising together once it acts (§5), "
         "which it reads as a sharp boundary between ID and OOD transitions and a confident predictor.",
    "2": "ROC curves of four dynamics models on HalfCheetah with the force applied: single deterministic, single "
         "probabilistic, deterministic ensemble, probabilistic ensemble. The paper concludes that accounting for "
         "both aleatoric and epistemic uncertainty (the probabilistic ensemble) matters most (§6.4.2); its Table 7 "
         "puts PEDM at 0.90 AUROC on HalfCheetah's severe force.",
    "3": "ROC curves of the particle aggregations on Reacher (its 3-D seven-joint arm) with the action magnitude "
         "disturbed: the minimum over particles does best, and the paper found this on every scenario (§6.4.3).",
    "4": "AUROC of every detector and the policy's reward over the force magnitude on Reacher, 100 episodes with "
         "random injection times per point, the minor (pink) and severe (brown) settings dotted: every detector "
         "improves as the force grows and the reward falls, and PEDM already detects well while the reward has "
         "dropped little (§6.4.4).",
}
runs = {t: [r for r in rec["runs"] if r.get("load_average_start")] for t, rec in records.items()}
out = {
    "renderer": "torchrl_ood.apps.paper_figures:render_figures",
    "figures": figures,
    "paper": paper,
    "command": "torchrl-ood benchmark --tasks TASK --nominal-episodes 50 --episodes 100 --magnitudes 0 0.05 0.1 0.25 "
               "0.5 1 1.5 --workers W --out RUN (the full protocol), torchrl-ood benchmark --out RUN --export "
               "docs/data, python docs/data/benchmark/results_figures.py docs/data, then torchrl-ood docs-pages "
               "(draws docs/img/results-figN-TASK.svg)",
    "machine": "the records': AMD EPYC, 2 cores, 1 torch thread, nice 10, W worker processes (pusher and halfcheetah: "
               "2, alone on the machine; reacher3d: 1, one run per core; each record's runs carry their load and "
               "workers); the SVGs drawn by matplotlib (its version in each SVG's metadata)",
    "date": "2026-12-21",
    "config": {"records": [f"docs/data/benchmark/{t}.json" for t in records], "episodes_per_cell": 100,
               "nominal_episodes": 50, "fig1": {k: records["pusher"]["fig1"][k] for k in ("condition", "seed",
                                                                                             "onset")}},
    "seeds": {"master": 0, "per_episode": "BenchmarkConfig.episode_seed; listed per condition in each record"},
    "policies": {t: rec["policy_sha256"] for t, rec in records.items()},
    "provenance": {**{k: records["pusher"]["provenance"][k] for k in ("machine", "versions")},
                   "load_average": [x for rs in runs.values() for r in rs
                                    for x in (*r["load_average_start"], *r["load_average_end"])]},
}
(data / "results-figures.json").write_text(json.dumps(out, indent=1) + "\n")
print("figures:", figures)
