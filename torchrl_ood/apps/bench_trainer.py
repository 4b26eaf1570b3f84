"""Benchmark: our TorchRL-built TD3 trainer vs a plain hand-written TD3 loop, same run, same settings.

TorchRL's ``sota-implementations/td3`` script needs hydra and the removed ``SyncDataCollector``, so it cannot run
with torchrl 0.15; the reference here is the plain loop that script describes, written out by hand with torch
and gymnasium only: step the env with actor + N(0, 0.1·bound) noise, store the transition in a preallocated
tensor ring buffer, then one TD3 gradient step per frame (clipped double Q, target smoothing, policy delay 2,
Polyak targets), 256x256 MLPs, batch 256, Adam 3e-4.

Both run the same number of frames after the same random warm-up, alternately (A B A B ...), with one torch
thread; the report gives medians of frames/s (whole loop), update time per gradient step and collection frames/s,
and the ratio ours / plain.

Example:
    $ torchrl-ood bench-trainer --task halfcheetah --frames 1500 --repeats 2
"""
from __future__ import annotations

import copy
import json
import statistics
import tempfile
import time

import gymnasium as gym
import numpy as np
import torch
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import ExplorationType
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import SoftUpdate, TD3Loss, ValueEstimators

from torchrl_ood.envs import get_task, make_env
from torchrl_ood.trainers.config import TD3Config
from torchrl_ood.trainers.networks import build_actor, build_critic
from torchrl_ood.trainers.td3 import train


def _mlp(inp: int, out: int, hidden: tuple[int, ...]) -> nn.Sequential:
    layers, d = [], inp
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, out))
    return nn.Sequential(*layers)


class _PlainTD3:
    """The plain loop's actor, twin critics, their targets and optimizers, and its TD3 gradient step."""

    def __init__(self, od: int, ad: int, hidden, low: torch.Tensor, high: torch.Tensor):
        self.low, self.high = low, high
        self.scale, self.mid = (high - low) / 2, (high + low) / 2
        self.bound = float(self.scale.max())
        self.actor = _mlp(od, ad, hidden)
        self.critics = nn.ModuleList([_mlp(od + ad, 1, hidden), _mlp(od + ad, 1, hidden)])
        self.actor_t, self.critics_t = copy.deepcopy(self.actor), copy.deepcopy(self.critics)
        for p in list(self.actor_t.parameters()) + list(self.critics_t.parameters()):
            p.requires_grad_(False)
        self.a_opt = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.c_opt = torch.optim.Adam(self.critics.parameters(), lr=3e-4)
        self.updates = 0

    def pi(self, net: nn.Module, o: torch.Tensor) -> torch.Tensor:
        return self.mid + self.scale * torch.tanh(net(o))

    def update(self, so, sa, sr, so2, sd) -> None:
        """One critic step; every 2nd, an actor step and Polyak target updates (tau 0.005)."""
        bound = self.bound
        with torch.no_grad():
            noise = (torch.randn_like(sa) * 0.2 * bound).clamp(-0.5 * bound, 0.5 * bound)
            a2 = (self.pi(self.actor_t, so2) + noise).clamp(self.low, self.high)
            x2 = torch.cat([so2, a2], -1)
            q_t = torch.min(self.critics_t[0](x2), self.critics_t[1](x2))
            y = sr + 0.99 * (1 - sd) * q_t
        x = torch.cat([so, sa], -1)
        c_loss = ((self.critics[0](x) - y) ** 2).mean() + ((self.critics[1](x) - y) ** 2).mean()
        self.c_opt.zero_grad(set_to_none=True)
        c_loss.backward()
        self.c_opt.step()
        self.updates += 1
        if self.updates % 2 == 0:
            a_loss = -self.critics[0](torch.cat([so, self.pi(self.actor, so)], -1)).mean()
            self.a_opt.zero_grad(set_to_none=True)
            a_loss.backward()
            self.a_opt.step()
            with torch.no_grad():
                for net, tgt in ((self.actor, self.actor_t), (self.critics, self.critics_t)):
                    for p, pt in zip(net.parameters(), tgt.parameters()):
                        pt.lerp_(p, 0.005)


def _timings(n: int, updates: int, wall: float, t_collect: float, t_update: float, c_collect: float,
             c_update: float) -> dict:
    """The figures every loop of this benchmark reports, from its frame / update counts and clocks."""
    return {"frames": n, "updates": updates, "wall_s": wall, "fps": n / wall,
            "update_ms": 1000 * t_update / max(updates, 1), "collect_fps": n / t_collect,
            "update_cpu_ms": 1000 * c_update / max(updates, 1), "collect_cpu_fps": n / c_collect,
            "cpu_fps": n / (c_update + c_collect)}


def plain_td3(task_name: str, frames: int, warmup: int, batch_size: int = 256, hidden=(256, 256),
              seed: int = 0, return_actor: bool = False) -> dict:
    """A plain TD3 loop (gymnasium + torch only), 1 gradient step per frame. Returns timing figures.

    Example:
        >>> r = plain_td3("cartpole", frames=300, warmup=200, batch_size=32, hidden=(16,))
        >>> r["frames"]
        300
    """
    task = get_task(task_name)
    if task.backend != "gym":
        raise ValueError("the plain reference loop supports gymnasium tasks only")
    torch.manual_seed(seed)
    env = gym.make(task.env_id, max_episode_steps=task.horizon)
    obs, _ = env.reset(seed=seed)
    od, ad = env.observation_space.shape[0], env.action_space.shape[0]
    low = torch.as_tensor(env.action_space.low, dtype=torch.float32)
    high = torch.as_tensor(env.action_space.high, dtype=torch.float32)
    td3 = _PlainTD3(od, ad, hidden, low, high)
    cap = frames
    buf_o, buf_a = torch.zeros(cap, od), torch.zeros(cap, ad)
    buf_r, buf_o2, buf_d = torch.zeros(cap, 1), torch.zeros(cap, od), torch.zeros(cap, 1)
    n = 0
    t_collect = t_update = c_collect = c_update = 0.0
    t0 = time.monotonic()
    while n < frames:
        tc, tcc = time.monotonic(), time.thread_time()
        o = torch.as_tensor(obs, dtype=torch.float32)
        if n < warmup:
            a = torch.as_tensor(env.action_space.sample(), dtype=torch.float32)
        else:
            with torch.no_grad():
                a = (td3.pi(td3.actor, o) + torch.randn(ad) * 0.1 * td3.scale).clamp(low, high)
        obs2, r, term, trunc, _ = env.step(a.numpy().astype(np.float64))
        buf_o[n], buf_a[n], buf_r[n] = o, a, float(r)
        buf_o2[n], buf_d[n] = torch.as_tensor(obs2, dtype=torch.float32), float(term)
        n += 1
        obs = env.reset()[0] if (term or trunc) else obs2
        t_collect += time.monotonic() - tc
        c_collect += time.thread_time() - tcc
        if n >= warmup and n >= batch_size:
            tu, tuc = time.monotonic(), time.thread_time()
            idx = torch.randint(0, n, (batch_size,))
            td3.update(buf_o[idx], buf_a[idx], buf_r[idx], buf_o2[idx], buf_d[idx])
            t_update += time.monotonic() - tu
            c_update += time.thread_time() - tuc
    out = _timings(n, td3.updates, time.monotonic() - t0, t_collect, t_update, c_collect, c_update)
    if return_actor:
        out["actor"] = lambda o: td3.pi(td3.actor, o)
    return out


def sota_style_td3(task_name: str, frames: int, warmup: int, batch_size: int = 256, hidden=(256, 256),
                   seed: int = 0, frames_per_batch: int = 100) -> dict:
    """The loop of TorchRL's ``sota-implementations/td3`` script, written out without hydra, on 0.15's ``Collector``.

    Collector (random warm-up, then actor + additive Gaussian noise), ``TensorDictReplayBuffer`` on
    ``LazyTensorStorage``, ``TD3Loss`` (critic step every update, actor step + ``SoftUpdate`` every 2nd),
    plain Adam, one update per frame, and nothing else (no eval, checkpoints or logging).

    Example:
        >>> r = sota_style_td3("cartpole", frames=300, warmup=200, batch_size=32, hidden=(16,))
        >>> r["frames"]
        300
    """
    torch.manual_seed(seed)
    env = make_env(task_name, seed=seed)
    spec = env.action_spec
    od, ad = env.observation_spec["observation"].shape[-1], spec.shape[-1]
    low, high = spec.space.low.float(), spec.space.high.float()
    bound = float(((high - low) / 2).max())
    actor = build_actor(od, ad, hidden, low, high)
    loss = TD3Loss(actor, build_critic(od, ad, hidden), action_spec=spec, num_qvalue_nets=2,
                   policy_noise=0.2 * bound, noise_clip=0.5 * bound, loss_function="l2")
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.99)
    updater = SoftUpdate(loss, tau=0.005)
    a_opt = torch.optim.Adam(list(loss.actor_network_params.flatten_keys().values()), lr=3e-4)
    c_opt = torch.optim.Adam(list(loss.qvalue_network_params.flatten_keys().values()), lr=3e-4)
    policy = TensorDictSequential(actor, AdditiveGaussianModule(spec=spec, sigma_init=1.0, sigma_end=1.0,
                                                                annealing_num_steps=1, std=0.1 * (high - low) / 2))
    collector = Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=frames,
                          init_random_frames=warmup, exploration_type=ExplorationType.RANDOM)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(frames), batch_size=batch_size)
    n = updates = 0
    t_collect = t_update = c_collect = c_update = 0.0
    t0 = time.monotonic()
    tc, tcc = time.monotonic(), time.thread_time()
    for batch in collector:
        rb.extend(batch.reshape(-1))
        n += batch.numel()
        t_collect += time.monotonic() - tc
        c_collect += time.thread_time() - tcc
        if n >= warmup and len(rb) >= batch_size:
            tu, tuc = time.monotonic(), time.thread_time()
            for _ in range(batch.numel()):
                sample = rb.sample()
                q_loss, _ = loss.value_loss(sample)
                c_opt.zero_grad()
                q_loss.backward()
                c_opt.step()
                updates += 1
                if updates % 2 == 0:
                    a_loss, _ = loss.actor_loss(sample)
                    a_opt.zero_grad()
                    a_loss.backward()
                    a_opt.step()
                    updater.step()
            t_update += time.monotonic() - tu
            c_update += time.thread_time() - tuc
        tc, tcc = time.monotonic(), time.thread_time()
    wall = time.monotonic() - t0
    collector.shutdown()
    return _timings(n, updates, wall, t_collect, t_update, c_collect, c_update)


def ours_td3(task_name: str, frames: int, warmup: int, batch_size: int = 256, hidden=(256, 256),
             seed: int = 0) -> dict:
    """Our trainer (:func:`torchrl_ood.trainers.td3.train`) with the plain loop's settings; timing figures.

    Evaluation and checkpoints are pushed past the end so only collection + updates are timed.

    Example:
        >>> r = ours_td3("cartpole", frames=300, warmup=200, batch_size=32, hidden=(16,))
        >>> r["frames"]
        300
    """
    with tempfile.TemporaryDirectory() as d:
        cfg = TD3Config.for_task(task_name, total_frames=frames, init_random_frames=warmup, batch_size=batch_size,
                                 hidden_sizes=tuple(hidden), seed=seed, eval_every=10 * frames, eval_episodes=1,
                                 checkpoint_every=10 * frames, buffer_size=frames, logger="none", progress=False,
                                 out_dir=d)
        t0 = time.monotonic()
        res = train(cfg)
        total = time.monotonic() - t0
    return {"frames": res.frames, "updates": res.updates, "wall_s": total, "fps": res.train_fps,
            "update_ms": res.update_ms, "collect_fps": res.collect_fps, "update_cpu_ms": res.update_cpu_ms,
            "collect_cpu_fps": res.collect_cpu_fps,
            "cpu_fps": res.frames / (res.updates * res.update_cpu_ms / 1000 + res.frames / res.collect_cpu_fps)}


def run_benchmark(task: str = "halfcheetah", frames: int = 1500, warmup: int = 500, repeats: int = 2,
                  threads: int = 1) -> dict:
    """Alternate ours / plain ``repeats`` times; return medians and ratios (ours / plain).

    Example:
        >>> out = run_benchmark("cartpole", frames=300, warmup=200, repeats=1)  # doctest: +SKIP
    """
    torch.set_num_threads(threads)
    runs = {"ours": [], "sota_style": [], "plain": []}
    for _ in range(repeats):
        runs["ours"].append(ours_td3(task, frames, warmup))
        runs["sota_style"].append(sota_style_td3(task, frames, warmup))
        runs["plain"].append(plain_td3(task, frames, warmup))
    metrics = ("fps", "update_ms", "collect_fps", "cpu_fps", "update_cpu_ms", "collect_cpu_fps")
    med = {k: {m: statistics.median(r[m] for r in v) for m in metrics}
           for k, v in runs.items()}
    # "fps" of ours excludes setup (env + storage construction), as the plain loop's does
    return {"task": task, "frames": frames, "warmup_random_frames": warmup, "repeats": repeats, "threads": threads,
            "batch_size": 256, "hidden": [256, 256], "update_to_data": 1.0, "median": med,
            "ratio_ours_over_plain": {m: med["ours"][m] / med["plain"][m] for m in med["ours"]},
            "ratio_ours_over_sota_style": {m: med["ours"][m] / med["sota_style"][m] for m in med["ours"]},
            "runs": runs}


def _cmd(args) -> int:
    out = run_benchmark(args.task, args.frames, args.warmup, args.repeats, args.threads)
    m = out["median"]
    print(f"TD3 benchmark on {args.task}: {args.frames} frames ({args.warmup} random warm-up), batch 256, 256x256, "
          f"1 update/frame, {args.threads} thread(s), medians of {args.repeats} alternating runs")
    print("wall clock (affected by other processes) | thread CPU time (the work itself)")
    print(f"{'':>10} {'frames/s':>10} {'update ms':>10} {'collect fr/s':>13} | {'frames/s':>10} {'update ms':>10} "
          f"{'collect fr/s':>13}")
    for k in ("ours", "sota_style", "plain"):
        print(f"{k:>10} {m[k]['fps']:10.1f} {m[k]['update_ms']:10.2f} {m[k]['collect_fps']:13.1f} | "
              f"{m[k]['cpu_fps']:10.1f} {m[k]['update_cpu_ms']:10.2f} {m[k]['collect_cpu_fps']:13.1f}")
    for name, key in (("/sota", "ratio_ours_over_sota_style"), ("/plain", "ratio_ours_over_plain")):
        r = out[key]
        print(f"{'ours' + name:>10} {r['fps']:10.3f} {r['update_ms']:10.3f} {r['collect_fps']:13.3f} | "
              f"{r['cpu_fps']:10.3f} {r['update_cpu_ms']:10.3f} {r['collect_cpu_fps']:13.3f}   (ratios)")
    if args.json:
        print(json.dumps(out, indent=2))
    return 0


def register_cli(subparsers) -> None:
    """Add ``bench-trainer`` to the ``torchrl-ood`` command line.

    Example:
        $ torchrl-ood bench-trainer --task halfcheetah --frames 1500
    """
    p = subparsers.add_parser("bench-trainer", help="TD3 trainer frames/s vs a plain hand-written TD3 loop")
    p.add_argument("--task", default="halfcheetah")
    p.add_argument("--frames", type=int, default=1500)
    p.add_argument("--warmup", type=int, default=500)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", action="store_true", help="also print all runs as JSON")
    p.set_defaults(func=_cmd)
