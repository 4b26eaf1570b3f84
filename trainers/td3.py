"""TD3 (Fujimoto et al., 2018) trainer assembled from TorchRL parts.

Parts: ``torchrl.collectors.Collector`` (with ``init_random_frames`` warm-up) drives the env with the actor plus
``AdditiveGaussianModule`` exploration; transitions go to a ``TensorDictReplayBuffer`` on a
``LazyTensorStorage``; ``TD3Loss`` (clipped double-Q, target-policy smoothing) gives the critic and the delayed
actor losses; ``SoftUpdate`` moves the target networks; a TorchRL logger (``CSVLogger`` by default) records
training and evaluation scalars. Every ``checkpoint_every`` frames the complete training state (networks,
targets, optimizers, replay contents, counters, RNG) is written atomically to ``<out_dir>/checkpoint.pt``;
``train(cfg, resume=True)`` continues from it. ``max_minutes`` stops a run cleanly at a wall-clock deadline:
it evaluates, checkpoints and exports the best-evaluation actor to ``<out_dir>/best_actor.safetensors``.

Example:
    >>> import tempfile
    >>> from torchrl_ood.trainers.td3 import TD3Config, train
    >>> cfg = TD3Config.for_task("cartpole", total_frames=200, init_random_frames=100, frames_per_batch=50,
    ...                          batch_size=32, hidden_sizes=(16, 16), eval_every=200, eval_episodes=1,
    ...                          checkpoint_every=100, progress=False, out_dir=tempfile.mkdtemp())
    >>> result = train(cfg)
    >>> result.frames
    200
"""
from __future__ import annotations

import copy
import hashlib
import io
import json
import math
import os
import signal
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import SoftUpdate, TD3Loss, ValueEstimators

from torchrl_ood.checkpoint import atomic_writer, save_tensors
from torchrl_ood.trainers.config import TD3Config
from torchrl_ood.trainers.networks import build_actor, build_critic

__all__ = ["TD3Config", "TD3Result", "train", "evaluate", "export_actor", "ACTOR_KIND", "register_cli"]

ACTOR_KIND = "td3-actor"
CHECKPOINT_NAME = "checkpoint.pt"
_STORED_KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
                ("next", "terminated"))


@dataclass
class TD3Result:
    """What :func:`train` returns.

    Example:
        >>> TD3Result(run_dir="r", frames=10, updates=5).frames
        10
    """

    run_dir: str
    frames: int
    updates: int
    wall_time_s: float = 0.0
    """Cumulative training wall time over all resumed sessions."""
    best_eval_return: float = float("nan")
    best_eval_frames: int = 0
    final_eval_return: float = float("nan")
    actor_path: str = ""
    stopped: str = ""
    """Why the run ended: ``"total_frames"``, ``"max_minutes"`` or ``"signal"``."""
    update_ms: float = float("nan")
    """Mean wall time of one gradient step (critic step + every ``policy_delay``-th actor step), ms."""
    update_cpu_ms: float = float("nan")
    """Like ``update_ms`` in thread CPU time (unaffected by other processes on the machine)."""
    collect_cpu_fps: float = float("nan")
    """Like ``collect_fps`` per second of thread CPU time."""
    collect_fps: float = float("nan")
    """Collector throughput (policy + env step + replay write), frames per second of collection time."""
    train_fps: float = float("nan")
    """Frames per second of this session's training loop (collection + updates + periodic evals and checkpoints;
    the final evaluation and export are excluded)."""
    evals: list = field(default_factory=list)


# A checkpoint is torch.save's zip followed by this marker and the SHA-256 of the zip: torch's zip reader checks no
# checksum, so without it a bit flip in the weights or the replay buffer would load silently.
_DIGEST_MARKER = b"TORCHRL-OOD-SHA256"
_ZIP_END = b"PK\x05\x06"  # a zip's end-of-central-directory record: 22 bytes from the end of a legacy checkpoint


def _atomic_torch_save(obj: Any, path: Path) -> None:
    with atomic_writer(path) as f:
        torch.save(obj, f)
        f.flush()
        f.seek(0)
        digest = hashlib.file_digest(f, "sha256").digest()
        f.seek(0, os.SEEK_END)
        f.write(_DIGEST_MARKER + digest)


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Load a training checkpoint without executing pickle code (``torch.load(weights_only=True)``).

    Raises :class:`torchrl_ood.checkpoint.CheckpointError` for a missing, truncated or foreign file.

    Example:
        >>> load_checkpoint("/nonexistent/checkpoint.pt")
        Traceback (most recent call last):
        ...
        torchrl_ood.checkpoint.CheckpointError: /nonexistent/checkpoint.pt: no such training checkpoint
    """
    from torchrl_ood.checkpoint import CheckpointError

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such training checkpoint")
    data = path.read_bytes()
    if data[-22:-18] != _ZIP_END:  # not a legacy checkpoint: the SHA-256 trailer must be there and match
        body, marker, digest = data[:-50], data[-50:-32], data[-32:]
        if marker != _DIGEST_MARKER:
            raise CheckpointError(f"{path}: not a torchrl-ood TD3 training checkpoint (truncated or corrupted?)")
        if hashlib.sha256(body).digest() != digest:
            raise CheckpointError(f"{path}: checksum mismatch, the training checkpoint was modified or corrupted")
        data = body
    try:
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, foreign pickle, ...
        raise CheckpointError(f"{path}: not a readable training checkpoint (truncated or corrupted?): {e}") from None
    if not isinstance(state, dict) or state.get("kind") != "td3-training":
        raise CheckpointError(f"{path}: not a torchrl-ood TD3 training checkpoint")
    return state


def evaluate(env, actor, episodes: int, max_steps: int) -> tuple[float, float, list[float]]:
    """Deterministic returns of ``actor`` over ``episodes`` episodes of ``env``: ``(mean, std, returns)``.

    Example:
        >>> import torch
        >>> from torchrl_ood.envs import make_env
        >>> from torchrl_ood.trainers.networks import build_actor
        >>> env = make_env("cartpole", seed=0)
        >>> actor = build_actor(4, 1, (8,), env.action_spec.space.low, env.action_spec.space.high)
        >>> mean, std, rets = evaluate(env, actor, episodes=2, max_steps=200)
        >>> len(rets)
        2
    """
    returns = []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(episodes):
            td = env.rollout(max_steps, actor, break_when_any_done=True)
            returns.append(float(td["next", "reward"].sum()))
    t = torch.tensor(returns)
    return float(t.mean()), float(t.std(unbiased=False)) if len(returns) > 1 else 0.0, returns


def export_actor(path: str | os.PathLike, actor_state: dict[str, torch.Tensor], cfg: TD3Config, obs_dim: int,
                 act_dim: int, metadata: dict[str, Any] | None = None) -> None:
    """Write actor weights (only) to a safetensors file of kind ``"td3-actor"`` that :func:`load_policy` reads.

    Example:
        >>> import tempfile, os, torch
        >>> from torchrl_ood.trainers.networks import build_actor
        >>> a = build_actor(4, 1, (8,), torch.tensor([-3.0]), torch.tensor([3.0]))
        >>> p = os.path.join(tempfile.mkdtemp(), "a.safetensors")
        >>> export_actor(p, a.state_dict(), TD3Config(hidden_sizes=(8,)), 4, 1)
    """
    from torchrl_ood.envs import get_task

    task = get_task(cfg.task)
    meta = {"task": cfg.task, "env_id": task.env_id, "backend": task.backend, "horizon": task.horizon,
            "obs_dim": obs_dim, "act_dim": act_dim, "hidden_sizes": list(cfg.hidden_sizes),
            "activation": "relu", "seed": cfg.seed}
    meta.update(metadata or {})
    save_tensors(path, {k: v for k, v in actor_state.items()}, kind=ACTOR_KIND, metadata=meta)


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
    # clone: a slice of the lazily allocated storage is a view, and torch.save would write the whole capacity
    return {k: v.clone() for k, v in flat.items()}


def _restore_buffer(rb: TensorDictReplayBuffer, state: dict[str, torch.Tensor] | None) -> None:
    if not state:
        return
    n = next(iter(state.values())).shape[0]
    td = TensorDict(dict(state), batch_size=[n]).unflatten_keys("|")
    rb.extend(td)


def train(config: TD3Config, resume: bool = False) -> TD3Result:
    """Train TD3 on ``config.task``; write logs, checkpoints and the best actor under ``config.out_dir``.

    With ``resume=True`` and a ``checkpoint.pt`` in ``out_dir``, training continues from it (frames, updates,
    optimizer moments, replay contents, RNG); otherwise it starts from scratch. Returns a :class:`TD3Result`.

    Example:
        >>> import tempfile
        >>> cfg = TD3Config.for_task("cartpole", total_frames=100, init_random_frames=50, frames_per_batch=50,
        ...                          batch_size=16, hidden_sizes=(8,), eval_episodes=1, progress=False,
        ...                          out_dir=tempfile.mkdtemp())
        >>> train(cfg).updates
        50
    """
    from torchrl_ood.envs import get_task

    cfg = config
    cfg.validate()
    task = get_task(cfg.task)
    torch.set_num_threads(cfg.num_threads)
    run_dir = Path(cfg.out_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = run_dir / CHECKPOINT_NAME
    state = load_checkpoint(ckpt_path) if (resume and ckpt_path.is_file()) else None
    cfg.save(run_dir / "config.json")

    torch.manual_seed(cfg.seed)
    frames = 0 if state is None else int(state["frames"])
    env = cfg.make_env(seed=cfg.seed + frames)
    eval_env = cfg.make_env(seed=cfg.seed + 10_000)
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_spec = env.action_spec
    act_dim = act_spec.shape[-1]
    low, high = act_spec.space.low.float(), act_spec.space.high.float()
    bound = float(((high - low) / 2).max())

    actor = build_actor(obs_dim, act_dim, cfg.hidden_sizes, low, high)
    critic = build_critic(obs_dim, act_dim, cfg.hidden_sizes)
    loss = TD3Loss(actor, critic, action_spec=act_spec, num_qvalue_nets=2, policy_noise=cfg.policy_noise * bound,
                   noise_clip=cfg.noise_clip * bound, loss_function=cfg.loss_function, delay_actor=True,
                   delay_qvalue=True)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
    target_updater = SoftUpdate(loss, tau=cfg.tau)
    actor_params = list(loss.actor_network_params.flatten_keys().values())
    critic_params = list(loss.qvalue_network_params.flatten_keys().values())
    actor_opt = _adam(actor_params, cfg.actor_lr)
    critic_opt = _adam(critic_params, cfg.critic_lr)

    noise = AdditiveGaussianModule(spec=act_spec, sigma_init=1.0, sigma_end=1.0, annealing_num_steps=1,
                                   mean=0.0, std=cfg.exploration_noise * (high - low) / 2)
    explore = TensorDictSequential(actor, noise)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size), batch_size=cfg.batch_size)

    updates, episodes, wall_before = 0, 0, 0.0
    best = {"return": -math.inf, "frames": 0, "actor": None}
    evals: list[dict] = []
    if state is not None:
        loss.load_state_dict(state["loss"])
        actor_opt.load_state_dict(state["actor_opt"])
        critic_opt.load_state_dict(state["critic_opt"])
        _restore_buffer(rb, state["buffer"])
        updates, episodes = int(state["updates"]), int(state["episodes"])
        wall_before = float(state["wall_time_s"])
        best = {"return": float(state["best_return"]), "frames": int(state["best_frames"]),
                "actor": state["best_actor"] or None}
        evals = [dict(zip(("frames", "mean", "std"), row)) for row in state["evals"].tolist()]
        torch.set_rng_state(state["torch_rng"])

    logger = _make_logger(cfg, run_dir)
    ood_hook = None
    if cfg.ood_eval_every:
        from torchrl_ood.hooks import OODEvalHook, pedm_refitter

        ood_hook = OODEvalHook(cfg.task, pedm_refitter(cfg.task), every_n_frames=cfg.ood_eval_every, logger=logger,
                               seed=cfg.seed + 20_000, start_frames=frames)

    def checkpoint() -> None:
        _atomic_torch_save({
            "kind": "td3-training", "config": json.dumps(cfg.to_dict()), "frames": frames, "updates": updates,
            "episodes": episodes, "wall_time_s": wall_before + (time.monotonic() - t_start),
            "loss": loss.state_dict(), "actor_opt": actor_opt.state_dict(), "critic_opt": critic_opt.state_dict(),
            "buffer": _buffer_state(rb), "best_return": best["return"], "best_frames": best["frames"],
            "best_actor": best["actor"] or {}, "torch_rng": torch.get_rng_state(),
            "evals": torch.tensor([[e["frames"], e["mean"], e["std"]] for e in evals], dtype=torch.float64)
            .reshape(-1, 3),
        }, ckpt_path)

    def run_eval(n: int) -> float:
        mean, std, _ = evaluate(eval_env, actor, n, task.horizon)
        evals.append({"frames": frames, "mean": mean, "std": std})
        if mean > best["return"]:
            best.update({"return": mean, "frames": frames,
                         "actor": {k: v.detach().clone() for k, v in actor.state_dict().items()}})
        if logger is not None:
            logger.log_scalar("eval/return_mean", mean, step=frames)
            logger.log_scalar("eval/return_std", std, step=frames)
        return mean

    stop_signal = {"hit": False}

    def _on_signal(signum, frame):  # finish the current round, then checkpoint and export
        stop_signal["hit"] = True

    old_handler = signal.signal(signal.SIGTERM, _on_signal) if _is_main_thread() else None

    remaining_random = max(0, cfg.init_random_frames - frames)
    collector = Collector(env, explore, frames_per_batch=cfg.frames_per_batch, total_frames=-1,
                          init_random_frames=remaining_random or None, exploration_type=ExplorationType.RANDOM,
                          auto_register_policy_transforms=False)  # a feed-forward actor: no InitTracker needed
    pbar = None
    if cfg.progress:
        from tqdm import tqdm

        import sys

        interval = 0.5 if sys.stderr.isatty() else 60.0  # log files get one line a minute
        pbar = tqdm(total=cfg.total_frames, initial=frames, desc=f"td3 {cfg.task}", unit="fr", smoothing=0.05,
                    mininterval=interval, maxinterval=max(interval, 10.0))

    t_start = time.monotonic()
    deadline = None if cfg.max_minutes is None else t_start + 60.0 * cfg.max_minutes
    collect_time, update_time, session_frames, session_updates = 0.0, 0.0, 0, 0
    collect_cpu, update_cpu = 0.0, 0.0  # thread CPU time: robust to other processes sharing the cores
    next_eval = (frames // cfg.eval_every + 1) * cfg.eval_every
    next_ckpt = (frames // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    last_return, running_return = float("nan"), 0.0  # episode returns from the batches (cheaper than RewardSum)
    stopped = "total_frames"
    steps_per_round = max(1, int(round(cfg.frames_per_batch * cfg.update_to_data)))
    try:
        t_c, t_cc = time.monotonic(), time.thread_time()
        for batch in collector:
            batch = batch.reshape(-1)
            n_new = batch.numel()
            rb.extend(batch.select(*_STORED_KEYS))
            collect_time += time.monotonic() - t_c
            collect_cpu += time.thread_time() - t_cc
            frames += n_new
            session_frames += n_new
            done = batch["next", "done"].squeeze(-1)
            finished_returns = []
            for r, d in zip(batch["next", "reward"].reshape(-1).tolist(), done.tolist()):
                running_return += r
                if d:
                    finished_returns.append(running_return)
                    running_return = 0.0
            if finished_returns:
                episodes += len(finished_returns)
                last_return = sum(finished_returns) / len(finished_returns)
                if logger is not None:
                    logger.log_scalar("train/episode_return", last_return, step=frames)
            if frames >= cfg.init_random_frames and len(rb) >= cfg.batch_size:
                t_u, t_uc = time.monotonic(), time.thread_time()
                for _ in range(steps_per_round):
                    sample = rb.sample()
                    q_loss, _ = loss.value_loss(sample)
                    critic_opt.zero_grad(set_to_none=True)
                    q_loss.backward()
                    critic_opt.step()
                    updates += 1
                    if updates % cfg.policy_delay == 0:
                        a_loss, _ = loss.actor_loss(sample)
                        actor_opt.zero_grad(set_to_none=True)
                        a_loss.backward()
                        actor_opt.step()
                        target_updater.step()
                update_time += time.monotonic() - t_u
                update_cpu += time.thread_time() - t_uc
                session_updates += steps_per_round
                if logger is not None and updates % (10 * steps_per_round) < steps_per_round:
                    logger.log_scalar("train/loss_qvalue", float(q_loss.detach()), step=frames)
            if frames >= next_eval:
                run_eval(cfg.eval_episodes)
                next_eval += cfg.eval_every
            if ood_hook is not None:
                ood_hook(frames, actor)
            now = time.monotonic()
            out_of_time = deadline is not None and now >= deadline
            finished = frames >= cfg.total_frames
            if frames >= next_ckpt and not (finished or out_of_time or stop_signal["hit"]):
                checkpoint()
                next_ckpt += cfg.checkpoint_every
            if pbar is not None:
                pbar.update(n_new)
                pbar.set_postfix(ret=f"{last_return:.1f}", best_eval=f"{best['return']:.1f}",
                                 fps=f"{session_frames / max(now - t_start, 1e-9):.0f}", refresh=False)
            if finished or out_of_time or stop_signal["hit"]:
                stopped = "total_frames" if finished else ("max_minutes" if out_of_time else "signal")
                break
            t_c, t_cc = time.monotonic(), time.thread_time()
    finally:
        collector.shutdown()
        if pbar is not None:
            pbar.close()
        if old_handler is not None:
            signal.signal(signal.SIGTERM, old_handler)

    t_loop_end = time.monotonic()
    final_mean = run_eval(cfg.eval_episodes) if frames > 0 else float("nan")
    checkpoint()
    wall = wall_before + (time.monotonic() - t_start)
    actor_path = run_dir / "best_actor.safetensors"
    best_state = best["actor"] or actor.state_dict()
    export_actor(actor_path, best_state, cfg, obs_dim, act_dim,
                 {"frames": best["frames"], "total_frames_trained": frames, "eval_return_mean": best["return"],
                  "wall_time_s": wall, "num_threads": cfg.num_threads})
    export_actor(run_dir / "final_actor.safetensors", actor.state_dict(), cfg, obs_dim, act_dim,
                 {"frames": frames, "eval_return_mean": final_mean, "wall_time_s": wall,
                  "num_threads": cfg.num_threads})
    result = TD3Result(
        run_dir=str(run_dir), frames=frames, updates=updates, wall_time_s=wall, best_eval_return=best["return"],
        best_eval_frames=best["frames"], final_eval_return=final_mean, actor_path=str(actor_path), stopped=stopped,
        update_ms=1000.0 * update_time / session_updates if session_updates else float("nan"),
        collect_fps=session_frames / collect_time if collect_time > 0 else float("nan"),
        update_cpu_ms=1000.0 * update_cpu / session_updates if session_updates else float("nan"),
        collect_cpu_fps=session_frames / collect_cpu if collect_cpu > 0 else float("nan"),
        train_fps=session_frames / max(t_loop_end - t_start, 1e-9), evals=evals,
    )
    (run_dir / "result.json").write_text(json.dumps(asdict(result), indent=2) + "\n")
    if logger is not None and hasattr(logger, "experiment") and hasattr(logger.experiment, "close"):
        try:
            logger.experiment.close()
        except Exception:
            pass
    return result


def _adam(params, lr: float) -> torch.optim.Optimizer:
    # fused Adam: one kernel over all tensors (the two critics are already stacked by TD3Loss); same update rule
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=lr)


def _is_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _make_logger(cfg: TD3Config, run_dir: Path):
    if cfg.logger == "none":
        return None
    if cfg.logger == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger(exp_name="td3", log_dir=str(run_dir / "logs"))
    from torchrl.record.loggers import CSVLogger

    return CSVLogger(exp_name="td3", log_dir=str(run_dir / "logs"))


# ----------------------------------------------------------------------------------------------------------- CLI
def _cmd_train(args) -> int:
    overrides = {"total_frames": args.frames, "max_minutes": args.max_minutes, "seed": args.seed,
                 "num_threads": args.threads, "logger": args.logger, "ood_eval_every": args.ood_eval_every,
                 "hidden_sizes": tuple(args.hidden) if args.hidden else None,
                 "randomise": _randomised_scenarios(args.randomise),
                 "randomise_probability": args.randomise_probability}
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
    from torchrl_ood.envs.scenarios import SEMANTIC_SCENARIOS

    if names is None:
        return None
    return tuple(names) or SEMANTIC_SCENARIOS


def register_cli(subparsers) -> None:
    """Add ``train-policy`` (and ``bench-trainer``) to the ``torchrl-ood`` command line.

    Example:
        $ torchrl-ood train-policy --task cartpole --max-minutes 8 --out runs/td3-cartpole
        $ torchrl-ood train-policy --task cartpole --out runs/td3-cartpole --resume
        $ torchrl-ood train-policy --task cartpole --randomise --out runs/td3-cartpole-robust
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
    p.add_argument("--randomise", nargs="*", default=None, metavar="SCENARIO",
                   help="domain randomisation: redraw these semantic scenarios (default with no names: all five) "
                        "at every episode from the suite's ranges (torchrl_ood.envs.randomisation)")
    p.add_argument("--randomise-probability", type=float, default=None,
                   help="chance that a randomised scenario is perturbed in an episode (default 0.5)")
    p.set_defaults(func=_cmd_train)
    try:
        from torchrl_ood.trainers import bench

        bench.register_cli(subparsers)
    except ImportError:
        pass


def main(argv: list[str] | None = None) -> int:
    """Run the trainer's commands without the full ``torchrl-ood`` CLI.

    Example:
        $ python -m torchrl_ood.trainers.td3 train-policy --task cartpole --max-minutes 8
    """
    import argparse

    parser = argparse.ArgumentParser(prog="python -m torchrl_ood.trainers.td3")
    register_cli(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
