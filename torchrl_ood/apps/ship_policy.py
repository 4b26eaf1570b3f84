"""Turn a finished TD3 run into a shipped policy: evaluate, write weights + model card, rebuild docs/policies.md.

The best-evaluation and the final actor of the run are both evaluated over 10 deterministic episodes on a fresh
env (seed 20_000); the better one becomes ``trainers/policies/<task>.safetensors`` (actor weights only) with its
model card ``trainers/policies/<task>.json``. ``docs/policies.md`` collects all cards.

Example:
    $ python -m torchrl_ood.apps.ship_policy --task cartpole --run runs/td3-cartpole-s0
    $ python -m torchrl_ood.apps.ship_policy --docs-only
"""
from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import torch

from torchrl_ood.checkpoint import load_tensors, save_tensors
from torchrl_ood.envs import get_task, make_env
from torchrl_ood.envs.randomisation import make_randomised_env
from torchrl_ood.trainers.evaluation import evaluate
from torchrl_ood.provenance import provenance
from torchrl_ood.trainers.loader import ACTOR_KIND, POLICY_DIR, load_policy, policy_sha256

DOCS = Path(__file__).resolve().parents[2] / "docs" / "policies.md"
EVAL_SEED = 20_000
EVAL_EPISODES = 10

#: Published TD3 returns we compare against, with their source and how comparable they are to our setting.
REFERENCES: dict[str, dict] = {
    "cartpole": {"return": 1000.0, "source": "Fujimoto et al. 2018 (TD3), InvertedPendulum-v1, 1000-step episodes",
                 "comparable": 200.0,
                 "note": "reward 1 per step while upright; our horizon is 200 steps, so the maximum is 200.",
                 "solved_threshold": 190.0,
                 "threshold_source": "gymnasium reward_threshold 950 / 1000 steps, scaled to 200 steps"},
    "halfcheetah": {"return": 9636.95, "source": "Fujimoto et al. 2018 (TD3), HalfCheetah-v1, 1M frames "
                    "(9636.95 +- 859.07); gymnasium v4/v5 reference runs report similar ~9-10k at 1M",
                    "comparable": 9636.95, "note": "same 1000-step horizon; we train for far fewer frames.",
                    "solved_threshold": 4800.0, "threshold_source": "gymnasium reward_threshold of HalfCheetah-v5"},
    "hopper": {"return": 3564.07, "source": "Fujimoto et al. 2018 (TD3), Hopper-v1, 1M frames (3564.07 +- 114.74)",
               "comparable": 3564.07, "note": "same 1000-step horizon; we train for far fewer frames.",
               "solved_threshold": 3800.0, "threshold_source": "gymnasium reward_threshold of Hopper-v5"},
    "reacher": {"return": -3.60, "source": "Fujimoto et al. 2018 (TD3), Reacher-v1, 50-step episodes "
                "(-3.60 +- 0.56)", "comparable": None,
                "note": "our episodes are 150 steps (paper horizon), not 50: the 50-step cost is mostly incurred "
                        "while moving to the target, so a solved 150-step episode should land around -4 to -7 "
                        "(our estimate, not a published number).",
                "solved_threshold": -6.0,
                "threshold_source": "gymnasium reward_threshold -3.75 at 50 steps plus ~100 near-target steps "
                                    "(our estimate)"},
    "reacher3d": {"return": -45.0, "source": "PEDM paper Table 7 nominal TD3 policy, PETS Reacher3D, 150 steps "
                  "(another arm and goal region: indicative only)", "comparable": None,
                  "note": "our own seven-joint arm (torchrl_ood/Reacher3D-v0): over 10 episodes (seed 20000) random "
                          "actions score -80, no action -94 (the arm falls), a gravity-compensating policy that "
                          "holds the rest pose -29; a policy that reaches the goal within ~0.3 s and holds it "
                          "should land around -2 to -5 (our estimate).",
                  "solved_threshold": -5.0, "threshold_source": "our estimate (no published number for this env)"},
    "pusher": {"return": -58.0, "source": "PEDM paper Table 7 nominal TD3 policy, PETS Pusher variant, 150 steps "
               "(different env version and reward scale: indicative only)", "comparable": None,
               "note": "no published TD3 number for gymnasium Pusher-v5 that we know of; random actions score "
                       "roughly -220 over 150 steps here, a policy that pushes the puck to the goal "
                       "around -30 to -45 (our estimate); a policy that reaches the puck without pushing it "
                       "scores about -55 to -65.",
               "solved_threshold": -40.0,
               "threshold_source": "our estimate (gymnasium's Pusher-v5 reward_threshold 0.0 at 100 steps is not "
                                   "reached by published agents)"},
    "dm-cartpole": {"return": 1000.0, "source": "dm-control cartpole/balance maximum per 1000 steps; TD3/DDPG-style "
                    "agents on states reach ~990-1000 (DMC benchmark tables, e.g. Tassa et al. 2018 D4PG/DDPG; "
                    "approximate)", "comparable": 200.0,
                    "note": "our horizon is 200 steps, so ~200 (reward <= 1 per step) is the solved score.",
                    "solved_threshold": 190.0, "threshold_source": "95 % of the 200-step maximum (our choice)"},
}


def _evaluate(task: str, path: Path) -> tuple[float, float, list[float]]:
    env = make_env(task, seed=EVAL_SEED)
    policy = load_policy(task, path=path, env=env)
    return evaluate(env, policy, EVAL_EPISODES, get_task(task).horizon)


def _evaluate_randomised(task: str, path: Path, config: dict) -> tuple[float, float, list[float]]:
    env = make_randomised_env(task, config["randomise"], config.get("randomise_probability", 0.5), seed=EVAL_SEED)
    return evaluate(env, load_policy(task, path=path, env=env), EVAL_EPISODES, get_task(task).horizon)


def ship(task: str, run_dir: str | Path, policy_dir: Path = POLICY_DIR, variant: str | None = None) -> dict:
    """Evaluate the run's actors, write ``<policy_dir>/<task>.safetensors`` + ``.json`` and return the card.

    ``variant`` ships a second policy of the task under ``<task>-<variant>`` (``"robust"``: a fallback trained
    with ``--randomise``); its card also records the return under the training randomisation.

    Example:
        >>> card = ship("cartpole", "runs/td3-cartpole-robust-s0", variant="robust")  # doctest: +SKIP
    """
    torch.set_num_threads(1)
    run_dir = Path(run_dir)
    result = json.loads((run_dir / "result.json").read_text())
    config = json.loads((run_dir / "config.json").read_text())
    candidates = {}
    for name in ("best_actor", "final_actor"):
        p = run_dir / f"{name}.safetensors"
        if p.is_file():
            candidates[name] = (_evaluate(task, p), p)
    choice = max(candidates, key=lambda k: candidates[k][0][0])
    (mean, std, returns), path = candidates[choice]
    tensors, meta = load_tensors(path, kind=ACTOR_KIND)
    ref = REFERENCES.get(task, {})
    comparable = ref.get("comparable")
    card = {
        "task": task, "env_id": meta.get("env_id"), "horizon": meta.get("horizon"),
        "algorithm": "TD3 (torchrl_ood.trainers.td3: TorchRL Collector, TD3Loss, SoftUpdate, AdditiveGaussianModule)",
        "actor": choice, "frames": int(meta.get("frames", 0)), "total_frames_trained": int(result["frames"]),
        "gradient_steps": int(result["updates"]), "wall_time_s": round(float(result["wall_time_s"]), 1),
        "wall_time_min": round(float(result["wall_time_s"]) / 60, 1),
        "machine": f"2-core shared CPU ({platform.processor() or platform.machine()}), no GPU",
        "threads": int(config.get("num_threads", 1)), "torch": torch.__version__,
        "eval_episodes": EVAL_EPISODES, "eval_seed": EVAL_SEED, "eval_deterministic": True,
        "eval_return_mean": round(mean, 3), "eval_return_std": round(std, 3),
        "eval_returns": [round(r, 3) for r in returns],
        "other_actor_eval": {k: round(v[0][0], 3) for k, v in candidates.items() if k != choice},
        "stopped": result.get("stopped"), "seed": int(config.get("seed", 0)), "config": config,
        "reference": ref,
        "gap_to_reference": (None if comparable is None else round(mean - comparable, 3)),
        "solved": (None if ref.get("solved_threshold") is None else bool(mean >= ref["solved_threshold"])),
        "gap_to_reference_pct": (None if not comparable else round(100.0 * (mean - comparable) / abs(comparable), 1)),
    }
    stem = task if variant is None else f"{task}-{variant}"
    if variant is not None:
        card["policy"], card["variant"] = stem, variant
    if config.get("randomise"):
        r_mean, r_std, _ = _evaluate_randomised(task, path, config)
        card["randomised_eval"] = {"return_mean": round(r_mean, 3), "return_std": round(r_std, 3),
                                   "episodes": EVAL_EPISODES, "seed": EVAL_SEED, "scenarios": config["randomise"],
                                   "probability": config.get("randomise_probability", 0.5)}
        primary = policy_dir / f"{task}.safetensors"
        if variant is not None and primary.is_file():  # the primary under the same randomisation, for comparison
            p_mean, p_std, _ = _evaluate_randomised(task, primary, config)
            card["randomised_eval"].update(primary_return_mean=round(p_mean, 3), primary_return_std=round(p_std, 3),
                                           primary_sha256=policy_sha256(path=primary))
    if config.get("init_actor"):
        init = Path(config["init_actor"])
        init = init if init.is_file() else policy_dir / f"{config['init_actor']}.safetensors"
        card["fine_tuned_from"] = {"policy": config["init_actor"], "critic_warmup_updates":
                                   config.get("critic_warmup_updates", 0),
                                   "sha256": policy_sha256(path=init) if init.is_file() else None}
    card["provenance"] = provenance()
    meta = dict(meta)
    meta.update({"eval_return_mean": mean, "eval_return_std": std, "eval_episodes": EVAL_EPISODES,
                 "frames": card["frames"]})
    policy_dir.mkdir(parents=True, exist_ok=True)
    save_tensors(policy_dir / f"{stem}.safetensors", tensors, kind=ACTOR_KIND, metadata=meta)
    (policy_dir / f"{stem}.json").write_text(json.dumps(card, indent=2) + "\n")
    return card


def _variant_lines(c: dict) -> list[str]:
    """The card's robust-fallback and fine-tuning bullets of ``docs/policies.md`` (none for a plain policy)."""
    robust = c.get("randomised_eval")
    return [
        *([f"- Robust fallback: trained with domain randomisation over {', '.join(robust['scenarios'])} "
           f"(each perturbed with probability {robust['probability']} per episode, magnitudes from "
           "`torchrl_ood.envs.randomisation`, the severe test magnitudes held out); return under that "
           f"randomisation {robust['return_mean']:.2f} ± {robust['return_std']:.2f} over "
           f"{robust['episodes']} episodes (seed {robust['seed']})"
           + ("" if "primary_return_mean" not in robust else
              f"; the primary's under the same draws {robust['primary_return_mean']:.2f} ± "
              f"{robust['primary_return_std']:.2f}")
           + ". Measured as a fallback in [Fallback results](fallback-results.md)."] if robust else []),
        *([f"- Fine-tuned from `{c['fine_tuned_from']['policy']}` (its actor, fresh critics trained "
           f"alone for {c['fine_tuned_from']['critic_warmup_updates']:,} gradient steps first): frames and "
           "wall time below are the fine-tuning's."] if c.get("fine_tuned_from") else []),
        *([f"- Hand-over training: `{c['config']['handover_from']}` started "
           f"{c['config']['handover_probability']:.0%} of the training episodes and handed over to the "
           "learner at a random step (`torchrl_ood.trainers.handover`), so that it learns from the states a "
           "primary leaves it."] if c["config"].get("handover_from") else []),
    ]


def write_docs(policy_dir: Path = POLICY_DIR, out: Path = DOCS) -> None:
    """Rebuild ``docs/policies.md`` from all model cards in ``policy_dir``.

    Example:
        >>> write_docs()  # doctest: +SKIP
    """
    cards = [json.loads(p.read_text()) for p in sorted(policy_dir.glob("*.json"))]
    lines = ["# Shipped TD3 policies (model cards)", "",
             "Trained with `torchrl-ood train-policy` (`torchrl_ood.trainers.td3`), one torch thread, on a 2-core "
             "shared CPU without GPU, under a wall-clock budget: far fewer frames than the 1M of the published "
             "numbers. Returns are the mean ± std over 10 deterministic episodes (eval seed 20000) at the task's "
             "horizon. Load one with `torchrl_ood.trainers.load_policy(task)`; the JSON card next to each "
             "`.safetensors` file in `trainers/policies/` has the full config. A wall time marked *(loaded)* comes "
             "from runs whose load exceeded the 2 cores (the card's `wall_time_loaded`; its section says how): an "
             "inflated figure, not the training's cost.", "",
             "Hyperparameters (all tasks): the TD3 authors' reference settings — actor and two critics 256x256 "
             "ReLU MLPs, Adam 3e-4, batch 256, γ 0.99, τ 0.005, policy delay 2, target-policy noise 0.2 clipped at "
             "0.5 and exploration noise N(0, 0.1), both as fractions of the action bound, one gradient step per "
             "frame, replay buffer 1e6. The PEDM paper's appendix ([its parameters](paper-parameters.md)) lists the defaults of a "
             "common TD3 library instead (batch 100, learning starts 100, same buffer/τ/γ/noises); we keep its "
             "τ, γ, buffer and noise values, and use batch 256 with 256x256 networks (the TD3 authors' current "
             "configuration) and a longer random warm-up (1k frames for cartpole/reacher-style short tasks, 2k–10k "
             "for the others, `trainers/configs/<task>.json`) because our runs are short and a larger warm-up "
             "stabilises the first critic updates. Each run is bounded by wall clock (`--max-minutes`), which "
             "is why frames differ per task; the shipped actor is the better (over 10 fresh episodes) of the "
             "run's best-periodic-evaluation and final actors.", "",
             "Train your own: `torchrl-ood train-policy --task halfcheetah --max-minutes 60 --out runs/hc` "
             "(or `python -m torchrl_ood.cli train-policy ...`, or `torchrl_ood.trainers.train(TD3Config"
             ".for_task(...))`); `--resume` continues a stopped or killed run from `runs/hc/checkpoint.safetensors`; "
             "`python -m torchrl_ood.apps.ship_policy --task halfcheetah --run runs/hc` evaluates it and writes the "
             "policy file and card. Benchmark: `torchrl-ood bench-trainer --task halfcheetah`. Fine-tune a shipped "
             "policy instead of starting from scratch: `--init-actor dm-cartpole --init-random-frames 0 "
             "--critic-warmup-updates 5000` starts the actor (and its target) from that policy and trains fresh "
             "critics alone for the first 5,000 gradient steps (how the fine-tuned robust fallbacks below were "
             "made, with `--randomise`); ship it with `--variant robust`. `--randomise` alone draws the five semantic "
             "faults; naming scenarios draws those, the sensor faults included (`--randomise body_mass force "
             "sensor_noise sensor_shutdown`; ranges in `torchrl_ood.envs.randomisation`). `--handover-from POLICY` "
             "lets that policy start each training episode and hands over at a random step, so that a fallback "
             "learns from the states a primary leaves it.", "",
             "| task | env | horizon | frames | wall time | eval return (10 ep.) | solved (threshold) | published TD3 "
             "| gap |",
             "|---|---|---|---|---|---|---|---|---|"]
    for c in cards:
        ref = c.get("reference") or {}
        gap = "n/a (not comparable)" if c.get("gap_to_reference") is None else (
            f"{c['gap_to_reference']:+.1f} ({c['gap_to_reference_pct']:+.1f} %) vs {ref.get('comparable')}")
        lines.append(f"| {c.get('policy', c['task'])} | {c['env_id']} | {c['horizon']} | {c['frames']:,} | {c['wall_time_min']} min{' (loaded)' if c.get('wall_time_loaded') else ''} | "
                     f"{c['eval_return_mean']:.1f} ± {c['eval_return_std']:.1f} | "
                     f"{ {True: 'yes', False: 'no', None: 'n/a'}[c.get('solved')]} ({ref.get('solved_threshold', 'n/a')}) | "
                     f"{ref.get('return', 'n/a')} | {gap} |")
    lines.append("")
    for c in cards:
        ref = c.get("reference") or {}
        cfg = c["config"]
        lines += [f"## {c.get('policy', c['task'])} ({c['env_id']}, horizon {c['horizon']})", "",
                  *_variant_lines(c),
                  f"- Frames: {c['frames']:,} (the shipped actor is the `{c['actor']}` of a run of "
                  f"{c['total_frames_trained']:,} frames, {c['gradient_steps']:,} gradient steps; stopped by "
                  f"{c['stopped']})",
                  f"- Wall time: {c['wall_time_min']} min on {c['machine']}, {c['threads']} torch thread(s), "
                  f"torch {c['torch']}",
                  f"- Eval return: {c['eval_return_mean']:.2f} ± {c['eval_return_std']:.2f} over 10 deterministic "
                  f"episodes (other actor of the run: {c.get('other_actor_eval')})",
                  f"- Seed: {c['seed']}; config: hidden {cfg['hidden_sizes']}, batch {cfg['batch_size']}, "
                  f"lr {cfg['actor_lr']}/{cfg['critic_lr']}, γ {cfg['gamma']}, τ {cfg['tau']}, policy delay "
                  f"{cfg['policy_delay']}, target noise {cfg['policy_noise']} (clip {cfg['noise_clip']}), exploration "
                  f"N(0, {cfg['exploration_noise']}) (fractions of the action bound), {cfg['init_random_frames']} "
                  f"random warm-up frames, {cfg['update_to_data']} update/frame",
                  f"- Published reference: {ref.get('return')} — {ref.get('source')}",
                  f"- Comparison: {ref.get('note')}"
                  + ("" if c.get("gap_to_reference") is None else
                     f" Gap to the comparable score {ref.get('comparable')}: {c['gap_to_reference']:+.1f} "
                     f"({c['gap_to_reference_pct']:+.1f} %)."),
                  ""]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    """CLI: ``python -m torchrl_ood.apps.ship_policy --task T --run DIR`` (or ``--docs-only``).

    Example:
        $ python -m torchrl_ood.apps.ship_policy --task reacher --run runs/td3-reacher-s0
    """
    parser = argparse.ArgumentParser(prog="python -m torchrl_ood.apps.ship_policy", description=__doc__.splitlines()[0])
    parser.add_argument("--task")
    parser.add_argument("--run")
    parser.add_argument("--docs-only", action="store_true")
    parser.add_argument("--variant", help="ship as <task>-<variant> (e.g. robust)")
    args = parser.parse_args(argv)
    if not args.docs_only:
        if not (args.task and args.run):
            parser.error("--task and --run are required (or --docs-only)")
        card = ship(args.task, args.run, variant=args.variant)
        print(json.dumps({k: card[k] for k in ("task", "frames", "wall_time_min", "eval_return_mean",
                                                "eval_return_std", "gap_to_reference")}, indent=2))
    write_docs()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
