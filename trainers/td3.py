"""TD3 (Fujimoto et al., 2018) trainer assembled from TorchRL parts.

Parts: ``torchrl.collectors.Collector`` (with ``init_random_frames`` warm-up) drives the env with the actor plus
``AdditiveGaussianModule`` exploration; transitions go to a ``TensorDictReplayBuffer`` on a
``LazyTensorStorage``; ``TD3Loss`` (clipped double-Q, target-policy smoothing) gives the critic and the delayed
actor losses; ``SoftUpdate`` moves the target networks; a TorchRL logger (``CSVLogger`` by default) records
training and evaluation scalars. Every ``checkpoint_every`` frames the complete training state is written to
``<out_dir>/checkpoint.safetensors`` (:mod:`torchrl_ood.trainers.resume`); ``train(cfg, resume=True)`` continues
from it, or from the ``checkpoint.pt`` of earlier versions. ``max_minutes`` stops a run cleanly at a wall-clock
deadline: it evaluates, checkpoints and exports the best-evaluation actor to ``<out_dir>/best_actor.safetensors``
(:mod:`torchrl_ood.trainers.evaluation`). The command line is ``torchrl-ood train-policy``
(:mod:`torchrl_ood.apps.train_policy`).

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

import json
import math
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import ExplorationType
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import SoftUpdate, TD3Loss, ValueEstimators
from torchrl.record.loggers import CSVLogger, TensorboardLogger
from tqdm import tqdm

from torchrl_ood.envs import get_task
from torchrl_ood.hooks import OODEvalHook, pedm_refitter
from torchrl_ood.trainers.config import TD3Config
from torchrl_ood.trainers.evaluation import evaluate, export_actor
from torchrl_ood.trainers.handover import HandOverExploration, with_step_counter
from torchrl_ood.trainers.loader import POLICY_DIR, load_policy, shipped_policies
from torchrl_ood.trainers.networks import build_actor, build_critic
from torchrl_ood.trainers.resume import find_checkpoint, load_checkpoint, restore, save_checkpoint

__all__ = ["TD3Config", "TD3Result", "train"]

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


@dataclass
class _Run:
    """Everything one training session holds: the TorchRL parts, the counters and the best actor so far."""

    cfg: TD3Config
    run_dir: Path
    horizon: int
    env: Any
    eval_env: Any
    actor: Any
    loss: TD3Loss
    target_updater: SoftUpdate
    actor_opt: torch.optim.Optimizer
    critic_opt: torch.optim.Optimizer
    explore: TensorDictModuleBase  # the collector's policy: actor + noise, or a HandOverExploration of it
    rb: TensorDictReplayBuffer
    obs_dim: int
    act_dim: int
    frames: int = 0
    updates: int = 0
    episodes: int = 0
    wall_before: float = 0.0
    best_return: float = -math.inf
    best_frames: int = 0
    best_actor: dict | None = None
    evals: list = field(default_factory=list)
    logger: Any = None
    ood_hook: Any = None
    # this session's timings: wall and thread CPU time (robust to other processes sharing the cores)
    t_start: float = 0.0
    collect_time: float = 0.0
    collect_cpu: float = 0.0
    update_time: float = 0.0
    update_cpu: float = 0.0
    session_frames: int = 0
    session_updates: int = 0
    last_return: float = float("nan")
    running_return: float = 0.0  # of the episode in progress (episode returns from the batches, cheaper than RewardSum)

    def wall(self) -> float:
        return self.wall_before + (time.monotonic() - self.t_start)


def _build(cfg: TD3Config, frames: int) -> _Run:
    """Envs, networks, TD3 loss, optimizers, exploration and replay buffer of a run at ``frames``."""
    task = get_task(cfg.task)
    torch.manual_seed(cfg.seed)
    env = cfg.make_env(seed=cfg.seed + frames)
    if cfg.handover_from is not None:
        env = with_step_counter(env)
    eval_env = cfg.make_env(seed=cfg.seed + 10_000)
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_spec = env.action_spec
    act_dim = act_spec.shape[-1]
    low, high = act_spec.space.low.float(), act_spec.space.high.float()
    bound = float(((high - low) / 2).max())
    actor = build_actor(obs_dim, act_dim, cfg.hidden_sizes, low, high)
    if cfg.init_actor is not None:  # before TD3Loss, which copies the actor into its target
        _load_init_actor(actor, cfg, env)
    critic = build_critic(obs_dim, act_dim, cfg.hidden_sizes)
    loss = TD3Loss(actor, critic, action_spec=act_spec, num_qvalue_nets=2, policy_noise=cfg.policy_noise * bound,
                   noise_clip=cfg.noise_clip * bound, loss_function=cfg.loss_function, delay_actor=True,
                   delay_qvalue=True)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
    target_updater = SoftUpdate(loss, tau=cfg.tau)
    actor_opt = _adam(list(loss.actor_network_params.flatten_keys().values()), cfg.actor_lr)
    critic_opt = _adam(list(loss.qvalue_network_params.flatten_keys().values()), cfg.critic_lr)
    noise = AdditiveGaussianModule(spec=act_spec, sigma_init=1.0, sigma_end=1.0, annealing_num_steps=1,
                                   mean=0.0, std=cfg.exploration_noise * (high - low) / 2)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size), batch_size=cfg.batch_size)
    explore = TensorDictSequential(actor, noise)
    if cfg.handover_from is not None:  # the primary starts the episodes (seeded per resumed session)
        explore = HandOverExploration(_policy(cfg.handover_from, env), explore, task.horizon,
                                      cfg.handover_probability, seed=cfg.seed + frames)
    return _Run(cfg=cfg, run_dir=Path(cfg.out_dir), horizon=task.horizon, env=env, eval_env=eval_env, actor=actor,
                loss=loss, target_updater=target_updater, actor_opt=actor_opt, critic_opt=critic_opt,
                explore=explore, rb=rb, obs_dim=obs_dim, act_dim=act_dim, frames=frames)


def _run_eval(run: _Run, n: int) -> float:
    """Evaluate the actor over ``n`` episodes; record it, keep the best actor, log it; returns the mean return."""
    mean, std, _ = evaluate(run.eval_env, run.actor, n, run.horizon)
    run.evals.append({"frames": run.frames, "mean": mean, "std": std})
    if mean > run.best_return:
        run.best_return, run.best_frames = mean, run.frames
        run.best_actor = {k: v.detach().clone() for k, v in run.actor.state_dict().items()}
    if run.logger is not None:
        run.logger.log_scalar("eval/return_mean", mean, step=run.frames)
        run.logger.log_scalar("eval/return_std", std, step=run.frames)
    return mean


def _step(run: _Run, batch: TensorDict) -> None:
    """One round after its batch (flat) is stored: count frames, track episode returns, the TD3 gradient steps."""
    cfg = run.cfg
    run.frames += batch.numel()
    run.session_frames += batch.numel()
    finished = []
    for r, d in zip(batch["next", "reward"].reshape(-1).tolist(), batch["next", "done"].reshape(-1).tolist()):
        run.running_return += r
        if d:
            finished.append(run.running_return)
            run.running_return = 0.0
    if finished:
        run.episodes += len(finished)
        run.last_return = sum(finished) / len(finished)
        if run.logger is not None:
            run.logger.log_scalar("train/episode_return", run.last_return, step=run.frames)
    if run.frames < cfg.init_random_frames or len(run.rb) < cfg.batch_size:
        return
    steps = max(1, int(round(cfg.frames_per_batch * cfg.update_to_data)))
    t_u, t_uc = time.monotonic(), time.thread_time()
    for _ in range(steps):
        sample = run.rb.sample()
        q_loss, _ = run.loss.value_loss(sample)
        run.critic_opt.zero_grad(set_to_none=True)
        q_loss.backward()
        run.critic_opt.step()
        run.updates += 1
        if run.updates % cfg.policy_delay == 0:
            if run.updates > cfg.critic_warmup_updates:
                a_loss, _ = run.loss.actor_loss(sample)
                run.actor_opt.zero_grad(set_to_none=True)
                a_loss.backward()
                run.actor_opt.step()
            run.target_updater.step()
    run.update_time += time.monotonic() - t_u
    run.update_cpu += time.thread_time() - t_uc
    run.session_updates += steps
    if run.logger is not None and run.updates % (10 * steps) < steps:
        run.logger.log_scalar("train/loss_qvalue", float(q_loss.detach()), step=run.frames)


def _loop(run: _Run) -> str:
    """Collect and train until ``total_frames``, the ``max_minutes`` deadline or SIGTERM; returns which stopped it.

    Evaluates every ``eval_every`` frames and checkpoints every ``checkpoint_every`` frames (not at the stop:
    :func:`_finish` does).
    """
    cfg = run.cfg
    stop_signal = {"hit": False}

    def _on_signal(signum, frame):  # finish the current round, then checkpoint and export
        stop_signal["hit"] = True

    old_handler = signal.signal(signal.SIGTERM, _on_signal) if _is_main_thread() else None
    remaining_random = max(0, cfg.init_random_frames - run.frames)
    collector = Collector(run.env, run.explore, frames_per_batch=cfg.frames_per_batch, total_frames=-1,
                          init_random_frames=remaining_random or None, exploration_type=ExplorationType.RANDOM,
                          auto_register_policy_transforms=False)  # a feed-forward actor: no InitTracker needed
    pbar = _progress_bar(cfg, run.frames)
    run.t_start = time.monotonic()
    deadline = None if cfg.max_minutes is None else run.t_start + 60.0 * cfg.max_minutes
    next_eval = (run.frames // cfg.eval_every + 1) * cfg.eval_every
    next_ckpt = (run.frames // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    stopped = "total_frames"
    try:
        t_c, t_cc = time.monotonic(), time.thread_time()
        for batch in collector:
            batch = batch.reshape(-1)
            run.rb.extend(batch.select(*_STORED_KEYS))
            run.collect_time += time.monotonic() - t_c
            run.collect_cpu += time.thread_time() - t_cc
            _step(run, batch)
            if run.frames >= next_eval:
                _run_eval(run, cfg.eval_episodes)
                next_eval += cfg.eval_every
            if run.ood_hook is not None:
                run.ood_hook(run.frames, run.actor)
            now = time.monotonic()
            out_of_time = deadline is not None and now >= deadline
            finished = run.frames >= cfg.total_frames
            if run.frames >= next_ckpt and not (finished or out_of_time or stop_signal["hit"]):
                save_checkpoint(run)
                next_ckpt += cfg.checkpoint_every
            if pbar is not None:
                pbar.update(batch.numel())
                pbar.set_postfix(ret=f"{run.last_return:.1f}", best_eval=f"{run.best_return:.1f}",
                                 fps=f"{run.session_frames / max(now - run.t_start, 1e-9):.0f}", refresh=False)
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
    return stopped


def _finish(run: _Run, stopped: str) -> TD3Result:
    """Final evaluation, checkpoint, best and final actor exports, ``result.json``; returns the result."""
    t_loop_end = time.monotonic()
    final_mean = _run_eval(run, run.cfg.eval_episodes) if run.frames > 0 else float("nan")
    save_checkpoint(run)
    wall = run.wall()
    actor_path = run.run_dir / "best_actor.safetensors"
    export_actor(actor_path, run.best_actor or run.actor.state_dict(), run.cfg, run.obs_dim, run.act_dim,
                 {"frames": run.best_frames, "total_frames_trained": run.frames, "eval_return_mean": run.best_return,
                  "wall_time_s": wall, "num_threads": run.cfg.num_threads})
    export_actor(run.run_dir / "final_actor.safetensors", run.actor.state_dict(), run.cfg, run.obs_dim, run.act_dim,
                 {"frames": run.frames, "eval_return_mean": final_mean, "wall_time_s": wall,
                  "num_threads": run.cfg.num_threads})

    def per(total: float, count: float, scale: float = 1.0) -> float:
        return scale * total / count if count > 0 else float("nan")

    result = TD3Result(
        run_dir=str(run.run_dir), frames=run.frames, updates=run.updates, wall_time_s=wall,
        best_eval_return=run.best_return, best_eval_frames=run.best_frames, final_eval_return=final_mean,
        actor_path=str(actor_path), stopped=stopped, update_ms=per(run.update_time, run.session_updates, 1000.0),
        collect_fps=per(run.session_frames, run.collect_time),
        update_cpu_ms=per(run.update_cpu, run.session_updates, 1000.0),
        collect_cpu_fps=per(run.session_frames, run.collect_cpu),
        train_fps=run.session_frames / max(t_loop_end - run.t_start, 1e-9), evals=run.evals,
    )
    (run.run_dir / "result.json").write_text(json.dumps(asdict(result), indent=2) + "\n")
    if run.logger is not None and hasattr(run.logger, "experiment") and hasattr(run.logger.experiment, "close"):
        try:
            run.logger.experiment.close()
        except Exception:
            pass
    return result


def train(config: TD3Config, resume: bool = False) -> TD3Result:
    """Train TD3 on ``config.task``; write logs, checkpoints and the best actor under ``config.out_dir``.

    With ``resume=True`` and a ``checkpoint.safetensors`` (or an earlier version's ``checkpoint.pt``) in
    ``out_dir``, training continues from it (frames, updates, optimizer moments, replay contents, RNG); otherwise
    it starts from scratch. Returns a :class:`TD3Result`.

    Example:
        >>> import tempfile
        >>> cfg = TD3Config.for_task("cartpole", total_frames=100, init_random_frames=50, frames_per_batch=50,
        ...                          batch_size=16, hidden_sizes=(8,), eval_episodes=1, progress=False,
        ...                          out_dir=tempfile.mkdtemp())
        >>> train(cfg).updates  # 2 rounds of 50 frames; the first ends the random warm-up: 50 gradient steps each
        100
    """
    cfg = config
    cfg.validate()
    torch.set_num_threads(cfg.num_threads)
    run_dir = Path(cfg.out_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    state = None
    if resume:
        path = find_checkpoint(run_dir)
        state = None if path is None else load_checkpoint(path)
    cfg.save(run_dir / "config.json")
    run = _build(cfg, 0 if state is None else int(state["frames"]))
    if state is not None:
        restore(run, state)
    run.logger = _make_logger(cfg, run_dir)
    if cfg.ood_eval_every:
        size = {} if cfg.ood_eval_hidden is None else {"hidden": tuple(cfg.ood_eval_hidden)}
        run.ood_hook = OODEvalHook(cfg.task, pedm_refitter(cfg.task, **size), every_n_frames=cfg.ood_eval_every,
                                   scenarios=cfg.ood_eval_scenarios, episodes=cfg.ood_eval_episodes,
                                   injection=cfg.ood_eval_onset, logger=run.logger, seed=cfg.seed + 20_000,
                                   start_frames=run.frames)
    return _finish(run, _loop(run))


def _policy(name: str, env):
    """The policy ``name``: a shipped stem or a ``.safetensors`` actor file, checked against ``env``."""
    path = Path(name)
    if not path.is_file():
        if name not in shipped_policies():
            raise ValueError(f"{name!r} is neither a file nor a shipped policy ({', '.join(shipped_policies())})")
        path = POLICY_DIR / f"{name}.safetensors"
    return load_policy(path=path, env=env)


def _load_init_actor(actor, cfg: TD3Config, env) -> None:
    """Copy the weights of ``cfg.init_actor`` (a shipped stem or a file, checked against ``env``) into ``actor``."""
    state = _policy(cfg.init_actor, env).state_dict()
    shapes = {k: tuple(v.shape) for k, v in actor.state_dict().items()}
    if shapes != {k: tuple(v.shape) for k, v in state.items()}:
        raise ValueError(f"init_actor {cfg.init_actor!r}: its layer shapes differ from an actor with hidden_sizes "
                         f"{list(cfg.hidden_sizes)}; pass the hidden sizes it was trained with")
    actor.load_state_dict(state)


def _adam(params, lr: float) -> torch.optim.Optimizer:
    # fused Adam: one kernel over all tensors (the two critics are already stacked by TD3Loss); same update rule
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=lr)


def _is_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _progress_bar(cfg: TD3Config, frames: int):
    if not cfg.progress:
        return None
    interval = 0.5 if sys.stderr.isatty() else 60.0  # log files get one line a minute
    return tqdm(total=cfg.total_frames, initial=frames, desc=f"td3 {cfg.task}", unit="fr", smoothing=0.05,
                mininterval=interval, maxinterval=max(interval, 10.0))


def _make_logger(cfg: TD3Config, run_dir: Path):
    if cfg.logger == "none":
        return None
    if cfg.logger == "tensorboard":
        return TensorboardLogger(exp_name="td3", log_dir=str(run_dir / "logs"))
    return CSVLogger(exp_name="td3", log_dir=str(run_dir / "logs"))
