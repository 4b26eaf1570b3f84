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
    $ python -m torchrl_ood.trainers.bench --task halfcheetah --frames 1500 --repeats 2
    $ torchrl-ood bench-trainer --task halfcheetah
"""
from __future__ import annotations

import argparse
import copy
import json
import statistics
import tempfile
import time

import torch
from torch import nn


def _mlp(inp: int, out: int, hidden: tuple[int, ...]) -> nn.Sequential:
    layers, d = [], inp
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, out))
    return nn.Sequential(*layers)


def plain_td3(task_name: str, frames: int, warmup: int, batch_size: int = 256, hidden=(256, 256),
              seed: int = 0, return_actor: bool = False) -> dict:
    """A plain TD3 loop (gymnasium + torch only), 1 gradient step per frame. Returns timing figures.

    Example:
        >>> r = plain_td3("cartpole", frames=300, warmup=200, batch_size=32, hidden=(16,))
        >>> r["frames"]
        300
    """
    import gymnasium as gym
    import numpy as np

    from torchrl_ood.envs import get_task

    task = get_task(task_name)
    if task.backend != "gym":
        raise ValueError("the plain reference loop supports gymnasium tasks only")
    torch.manual_seed(seed)
    env = gym.make(task.env_id, max_episode_steps=task.horizon)
    obs, _ = env.reset(seed=seed)
    od, ad = env.observation_space.shape[0], env.action_space.shape[0]
    low = torch.as_tensor(env.action_space.low, dtype=torch.float32)
    high = torch.as_tensor(env.action_space.high, dtype=torch.float32)
    scale, mid = (high - low) / 2, (high + low) / 2
    bound = float(scale.max())
    actor = _mlp(od, ad, hidden)
    critics = nn.ModuleList([_mlp(od + ad, 1, hidden), _mlp(od + ad, 1, hidden)])
    actor_t, critics_t = copy.deepcopy(actor), copy.deepcopy(critics)
    for p in list(actor_t.parameters()) + list(critics_t.parameters()):
        p.requires_grad_(False)
    a_opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
    c_opt = torch.optim.Adam(critics.parameters(), lr=3e-4)
    cap = frames
    buf_o, buf_a = torch.zeros(cap, od), torch.zeros(cap, ad)
    buf_r, buf_o2, buf_d = torch.zeros(cap, 1), torch.zeros(cap, od), torch.zeros(cap, 1)

    def pi(net, o):
        return mid + scale * torch.tanh(net(o))

    n, updates = 0, 0
    t_collect = t_update = 0.0
    t0 = time.monotonic()
    while n < frames:
        tc = time.monotonic()
        o = torch.as_tensor(obs, dtype=torch.float32)
        if n < warmup:
            a = torch.as_tensor(env.action_space.sample(), dtype=torch.float32)
        else:
            with torch.no_grad():
                a = (pi(actor, o) + torch.randn(ad) * 0.1 * scale).clamp(low, high)
        obs2, r, term, trunc, _ = env.step(a.numpy().astype(np.float64))
        buf_o[n], buf_a[n], buf_r[n] = o, a, float(r)
        buf_o2[n], buf_d[n] = torch.as_tensor(obs2, dtype=torch.float32), float(term)
        n += 1
        obs = env.reset()[0] if (term or trunc) else obs2
        t_collect += time.monotonic() - tc
        if n >= warmup and n >= batch_size:
            tu = time.monotonic()
            idx = torch.randint(0, n, (batch_size,))
            so, sa, sr, so2, sd = buf_o[idx], buf_a[idx], buf_r[idx], buf_o2[idx], buf_d[idx]
            with torch.no_grad():
                noise = (torch.randn_like(sa) * 0.2 * bound).clamp(-0.5 * bound, 0.5 * bound)
                a2 = (pi(actor_t, so2) + noise).clamp(low, high)
                x2 = torch.cat([so2, a2], -1)
                q_t = torch.min(critics_t[0](x2), critics_t[1](x2))
                y = sr + 0.99 * (1 - sd) * q_t
            x = torch.cat([so, sa], -1)
            c_loss = ((critics[0](x) - y) ** 2).mean() + ((critics[1](x) - y) ** 2).mean()
            c_opt.zero_grad(set_to_none=True)
            c_loss.backward()
            c_opt.step()
            updates += 1
            if updates % 2 == 0:
                a_loss = -critics[0](torch.cat([so, pi(actor, so)], -1)).mean()
                a_opt.zero_grad(set_to_none=True)
                a_loss.backward()
                a_opt.step()
                with torch.no_grad():
                    for net, tgt in ((actor, actor_t), (critics, critics_t)):
                        for p, pt in zip(net.parameters(), tgt.parameters()):
                            pt.lerp_(p, 0.005)
            t_update += time.monotonic() - tu
    wall = time.monotonic() - t0
    out = {"frames": n, "updates": updates, "wall_s": wall, "fps": n / wall,
           "update_ms": 1000 * t_update / max(updates, 1), "collect_fps": n / t_collect}
    if return_actor:
        out["actor"] = lambda o: pi(actor, o)
    return out


def ours_td3(task_name: str, frames: int, warmup: int, batch_size: int = 256, hidden=(256, 256),
             seed: int = 0) -> dict:
    """Our trainer (:func:`torchrl_ood.trainers.td3.train`) with the plain loop's settings; timing figures.

    Evaluation and checkpoints are pushed past the end so only collection + updates are timed.

    Example:
        >>> r = ours_td3("cartpole", frames=300, warmup=200, batch_size=32, hidden=(16,))
        >>> r["frames"]
        300
    """
    from torchrl_ood.trainers.config import TD3Config
    from torchrl_ood.trainers.td3 import train

    with tempfile.TemporaryDirectory() as d:
        cfg = TD3Config.for_task(task_name, total_frames=frames, init_random_frames=warmup, batch_size=batch_size,
                                 hidden_sizes=tuple(hidden), seed=seed, eval_every=10 * frames, eval_episodes=1,
                                 checkpoint_every=10 * frames, buffer_size=frames, logger="none", progress=False,
                                 out_dir=d)
        t0 = time.monotonic()
        res = train(cfg)
        total = time.monotonic() - t0
    return {"frames": res.frames, "updates": res.updates, "wall_s": total, "fps": res.train_fps,
            "update_ms": res.update_ms, "collect_fps": res.collect_fps}


def run_benchmark(task: str = "halfcheetah", frames: int = 1500, warmup: int = 500, repeats: int = 2,
                  threads: int = 1) -> dict:
    """Alternate ours / plain ``repeats`` times; return medians and ratios (ours / plain).

    Example:
        >>> out = run_benchmark("cartpole", frames=300, warmup=200, repeats=1)  # doctest: +SKIP
    """
    torch.set_num_threads(threads)
    runs = {"ours": [], "plain": []}
    for _ in range(repeats):
        runs["ours"].append(ours_td3(task, frames, warmup))
        runs["plain"].append(plain_td3(task, frames, warmup))
    med = {k: {m: statistics.median(r[m] for r in v) for m in ("fps", "update_ms", "collect_fps")}
           for k, v in runs.items()}
    # "fps" of ours excludes setup (env + storage construction), as the plain loop's does
    return {"task": task, "frames": frames, "warmup_random_frames": warmup, "repeats": repeats, "threads": threads,
            "batch_size": 256, "hidden": [256, 256], "update_to_data": 1.0, "median": med,
            "ratio_ours_over_plain": {m: med["ours"][m] / med["plain"][m] for m in med["ours"]}, "runs": runs}


def _cmd(args) -> int:
    out = run_benchmark(args.task, args.frames, args.warmup, args.repeats, args.threads)
    m, r = out["median"], out["ratio_ours_over_plain"]
    print(f"TD3 benchmark on {args.task}: {args.frames} frames ({args.warmup} random warm-up), batch 256, 256x256, "
          f"1 update/frame, {args.threads} thread(s), medians of {args.repeats} alternating runs")
    print(f"{'':>8} {'frames/s':>10} {'update ms/step':>15} {'collect frames/s':>17}")
    for k in ("ours", "plain"):
        print(f"{k:>8} {m[k]['fps']:10.1f} {m[k]['update_ms']:15.2f} {m[k]['collect_fps']:17.1f}")
    print(f"{'ratio':>8} {r['fps']:10.3f} {r['update_ms']:15.3f} {r['collect_fps']:17.3f}   (ours / plain)")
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


def main(argv: list[str] | None = None) -> int:
    """``python -m torchrl_ood.trainers.bench [--task ...]``.

    Example:
        $ python -m torchrl_ood.trainers.bench --task halfcheetah
    """
    parser = argparse.ArgumentParser(prog="python -m torchrl_ood.trainers.bench")
    sub = parser.add_subparsers(dest="command")
    register_cli(sub)
    argv = list(argv) if argv is not None else None
    import sys

    args = parser.parse_args(["bench-trainer"] + (argv if argv is not None else sys.argv[1:]))
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
