"""``torchrl-ood train-policy``: train a TD3 policy on a task of the suite (:func:`torchrl_ood.trainers.td3.train`).

Options override the task's config (:meth:`TD3Config.for_task`); ``--resume`` continues a stopped or killed run
from its checkpoint with the config it saved.

Example:
    $ torchrl-ood train-policy --task cartpole --max-minutes 8 --out runs/td3-cartpole
    $ torchrl-ood train-policy --task cartpole --out runs/td3-cartpole --resume
"""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from torchrl_ood.envs.scenarios import SEMANTIC_SCENARIOS
from torchrl_ood.trainers.config import TD3Config
from torchrl_ood.trainers.td3 import train


def _cmd_train(args) -> int:
    overrides = {"total_frames": args.frames, "max_minutes": args.max_minutes, "seed": args.seed,
                 "num_threads": args.threads, "logger": args.logger, "ood_eval_every": args.ood_eval_every,
                 "ood_eval_hidden": args.ood_eval_hidden, "ood_eval_scenarios": args.ood_eval_scenarios,
                 "ood_eval_episodes": args.ood_eval_episodes, "ood_eval_onset": args.ood_eval_onset,
                 "hidden_sizes": tuple(args.hidden) if args.hidden else None,
                 "randomise": _randomised_scenarios(args.randomise),
                 "randomise_probability": args.randomise_probability, "init_actor": args.init_actor,
                 "critic_warmup_updates": args.critic_warmup_updates,
                 "init_random_frames": args.init_random_frames, "actor_lr": args.actor_lr,
                 "handover_from": args.handover_from, "handover_probability": args.handover_probability}
    out = args.out or f"runs/td3-{args.task}-s{args.seed if args.seed is not None else 0}"
    saved = Path(out) / "config.json"
    if args.resume and saved.is_file():
        values = json.loads(saved.read_text())
        values.update({k: v for k, v in overrides.items() if v is not None})
        cfg = TD3Config.from_dict(values)
    else:
        cfg = TD3Config.for_task(args.task, **overrides)
    cfg.out_dir = out
    cfg.progress = not args.no_progress
    result = train(cfg, resume=args.resume)
    print(json.dumps({k: v for k, v in asdict(result).items() if k != "evals"}, indent=2))
    return 0


def _randomised_scenarios(names: list[str] | None) -> tuple[str, ...] | None:
    """``--randomise`` alone: every semantic scenario; with names: those; absent: None (the config's value)."""
    if names is None:
        return None
    return tuple(names) or SEMANTIC_SCENARIOS


def register_cli(subparsers) -> None:
    """Add ``train-policy`` to the ``torchrl-ood`` command line.

    Example:
        $ torchrl-ood train-policy --task cartpole --max-minutes 8 --out runs/td3-cartpole
        $ torchrl-ood train-policy --task cartpole --out runs/td3-cartpole --resume
        $ torchrl-ood train-policy --task cartpole --randomise --out runs/td3-cartpole-robust
        $ torchrl-ood train-policy --task cartpole --randomise --init-actor cartpole --init-random-frames 0 \
            --critic-warmup-updates 5000 --out runs/td3-cartpole-robust-ft
    """
    p = subparsers.add_parser("train-policy", help="train a TD3 policy on a task of the suite")
    p.add_argument("--task", required=True, help="task name (see torchrl_ood.envs.TASKS)")
    p.add_argument("--frames", type=int, default=None, help="total env frames (default: per-task config)")
    p.add_argument("--max-minutes", type=float, default=None, help="wall-clock budget of this process")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default 1)")
    p.add_argument("--logger", choices=["csv", "tensorboard", "none"], default=None)
    p.add_argument("--hidden", type=int, nargs="+", default=None, help="hidden widths, e.g. --hidden 64 64")
    p.add_argument("--out", default=None, help="run directory (default runs/td3-<task>-s<seed>)")
    p.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt if present")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    p.add_argument("--ood-eval-every", type=int, default=None, help="frames between OOD evaluations (0/unset: off)")
    p.add_argument("--ood-eval-hidden", type=int, nargs="+", default=None, metavar="WIDTH",
                   help="hidden widths of the refitted PEDM (default: the task's)")
    p.add_argument("--ood-eval-scenarios", nargs="+", default=None, metavar="SCENARIO",
                   help="scenarios of each OOD evaluation (default: every severe one of the task)")
    p.add_argument("--ood-eval-episodes", type=int, default=None, help="episodes per env version (default 2)")
    p.add_argument("--ood-eval-onset", type=int, default=None,
                   help="fixed onset step (default: drawn within the policy's nominal episode length)")
    p.add_argument("--randomise", nargs="*", default=None, metavar="SCENARIO",
                   help="domain randomisation: redraw these scenarios (default with no names: the five semantic "
                        "ones; the sensor ones on request) at every episode from the suite's ranges "
                        "(torchrl_ood.envs.randomisation)")
    p.add_argument("--randomise-probability", type=float, default=None,
                   help="chance that a randomised scenario is perturbed in an episode (default 0.5)")
    p.add_argument("--init-actor", default=None, metavar="POLICY",
                   help="fine-tune: start the actor from a shipped policy stem (e.g. dm-cartpole) or an actor file")
    p.add_argument("--critic-warmup-updates", type=int, default=None,
                   help="gradient steps that train the critics only, the actor frozen (default 0)")
    p.add_argument("--init-random-frames", type=int, default=None,
                   help="frames of uniform random actions before the policy acts (default: per-task config; "
                        "0 with --init-actor)")
    p.add_argument("--actor-lr", type=float, default=None,
                   help="actor learning rate (default: per-task config; a fine-tune may want a smaller one)")
    p.add_argument("--handover-from", default=None, metavar="POLICY",
                   help="hand-over training of a fallback: this primary (a shipped stem or an actor file) starts "
                        "the episodes and the learner takes over at a random step (torchrl_ood.trainers.handover)")
    p.add_argument("--handover-probability", type=float, default=None,
                   help="with --handover-from: the share of episodes handed over (default 0.5)")
    p.set_defaults(func=_cmd_train)
