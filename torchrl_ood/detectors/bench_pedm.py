"""Speed benchmarks of the detector, each printed with its reference measured in the same run.

``torchrl-ood bench-detector`` measures:

1. batched scoring throughput (N = 4096 HalfCheetah-sized transitions, B = 5, 4 × 200 hidden, K = 200), also as a
   share of this CPU's fp32 matmul rate, and against a naive scorer that draws fresh normals per transition;
2. the online overhead of ``OODTransform``: ``env.rollout(1000)`` on HalfCheetah-v5 with vs without it, same
   policy (the shipped TD3 actor when there is one); for context also with a 1 × 16 model (the fixed per-step
   cost) and on a SerialEnv of 8 sub-envs;
3. ensemble training steps/s at batch 256 per member, batched ``[B, in, out]`` weights vs a Python loop over B
   separate MLPs with their own optimisers.

Timings are medians over repetitions; the two sides of each ratio alternate within one run.

Example:
    $ torchrl-ood bench-detector --threads 2
"""
from __future__ import annotations

import statistics
import time

import torch
from tensordict import TensorDict
from torch import nn
from torch.nn import functional as F

from torchrl_ood.data import Transitions
from torchrl_ood.detectors.ensemble import GaussianEnsemble
from torchrl_ood.detectors.pedm import PEDM

OBS, ACT, HIDDEN, MEMBERS = 17, 6, (200, 200, 200, 200), 5


def _median_time(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _random_detector(particles: int = 200, hidden=HIDDEN) -> PEDM:
    obs = torch.randn(4, 64, OBS)
    td = TensorDict({"observation": obs, "action": torch.rand(4, 64, ACT) * 2 - 1,
                     "next": {"observation": obs + 0.1 * torch.randn_like(obs)}}, [4, 64])
    return PEDM.fit(td, hidden=hidden, members=MEMBERS, particles=particles, max_epochs=1, progress=False)


def naive_sampling_score(detector: PEDM, data: Transitions) -> torch.Tensor:
    """Reference: explicit particles with fresh normals for every transition, then the min-MSE (eqs. 4–6)."""
    mean, var = detector.predict_delta(data)  # [B, N, D]
    target = detector._targets(data)
    noise = torch.randn(mean.shape[0], mean.shape[1], detector.particles, mean.shape[2])
    particles = mean.unsqueeze(2) + var.sqrt().unsqueeze(2) * noise  # [B, N, K, D]
    return (particles - target[None, :, None]).square().mean(-1).amin(dim=(0, 2))


def _scoring_flops_per_transition(detector: PEDM) -> float:
    widths = [OBS + ACT, *HIDDEN, 2 * OBS]
    net = sum(2 * a * b for a, b in zip(widths[:-1], widths[1:])) * MEMBERS
    return net + 2 * 2 * MEMBERS * detector.particles * OBS  # two [N, D] x [D, K] products per member


def bench_scoring(n: int = 4096, reps: int = 7) -> dict:
    detector = _random_detector()
    data = Transitions(torch.randn(n, OBS), torch.rand(n, ACT) * 2 - 1, torch.randn(n, OBS), torch.zeros(n))
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    with torch.no_grad():
        detector._safe_score(data)
        ours = _median_time(lambda: detector._safe_score(data), reps)
        naive = _median_time(lambda: naive_sampling_score(detector, data), max(3, reps // 2))
        matmul = _median_time(lambda: a @ b, reps * 3)
    matmul_flops = 2 * 1024**3 / matmul
    rate = n / ours
    return {
        "scoring transitions/s": rate,
        "naive scorer transitions/s": n / naive,
        "speed-up vs naive": naive / ours,
        "fp32 matmul GFLOP/s": matmul_flops / 1e9,
        "share of matmul rate": rate * _scoring_flops_per_transition(detector) / matmul_flops,
    }


def _actor():
    from tensordict.nn import TensorDictModule

    from torchrl_ood.trainers import load_policy, shipped_tasks

    if "halfcheetah" in shipped_tasks():
        return load_policy("halfcheetah"), "shipped TD3 actor"
    net = nn.Sequential(nn.Linear(OBS, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, ACT), nn.Tanh())
    return TensorDictModule(net, ["observation"], ["action"]), "untrained 256x256 TD3-shaped actor"


def bench_online(steps: int = 1000, reps: int = 5, hidden=HIDDEN, envs: int = 1) -> dict:
    """``env.rollout(steps)`` on HalfCheetah-v5 with vs without OODTransform; ``envs`` > 1 batches sub-envs in a
    SerialEnv (one detector call per step for all of them). Keys name the model and batch when not the default."""
    from torchrl.envs import SerialEnv

    from torchrl_ood.envs import make_env
    from torchrl_ood.transforms.ood import OODTransform

    detector = _random_detector(hidden=hidden)
    detector.threshold_ = 1.0
    actor, actor_name = _actor()

    def env():
        return make_env("halfcheetah", seed=0) if envs == 1 else SerialEnv(envs, lambda: make_env("halfcheetah"))

    plain = env()
    # Appended to the env's own Compose: no perturbation sits in between, so no extra TransformedEnv layer.
    monitored = env().append_transform(OODTransform(detector))
    plain_times, monitored_times = [], []
    with torch.no_grad():
        plain.rollout(50, actor), monitored.rollout(50, actor)
        for _ in range(reps):
            plain_times.append(_median_time(lambda: plain.rollout(steps, actor, break_when_any_done=False), 1))
            monitored_times.append(_median_time(lambda: monitored.rollout(steps, actor, break_when_any_done=False), 1))
    base, ood = statistics.median(plain_times), statistics.median(monitored_times)
    case = "" if (tuple(hidden), envs) == (HIDDEN, 1) else f" [{'x'.join(map(str, hidden))}, {envs} env]"
    return {"policy": actor_name, f"rollout s (plain){case}": base, f"rollout s (with OODTransform){case}": ood,
            f"online overhead ratio{case}": ood / base, f"added ms per step{case}": (ood - base) / steps * 1e3}


class _MemberMLP(nn.Module):
    """One Gaussian MLP member as a plain nn.Sequential: the per-member loop reference."""

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        widths = [in_dim, *HIDDEN]
        layers = []
        for a, b in zip(widths[:-1], widths[1:]):
            layers += [nn.Linear(a, b), nn.SiLU()]
        self.body = nn.Sequential(*layers, nn.Linear(widths[-1], 2 * out_dim))
        self.max_logvar = nn.Parameter(torch.full((out_dim,), 0.5))
        self.min_logvar = nn.Parameter(torch.full((out_dim,), -10.0))

    def loss(self, x, y, weight_decay: float):
        mean, raw = self.body(x).chunk(2, -1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - raw)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        nll = ((mean - y).square() * torch.exp(-logvar) + logvar).mean()
        l2 = sum(weight_decay * m.weight.square().sum() / 2 for m in self.body if isinstance(m, nn.Linear))
        return nll + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum()) + l2


def bench_training(batch: int = 256, steps: int = 30, reps: int = 5) -> dict:
    x, y = torch.randn(MEMBERS, batch, OBS + ACT), torch.randn(MEMBERS, batch, OBS)
    ensemble = GaussianEnsemble(OBS + ACT, OBS, HIDDEN, MEMBERS)
    opt = torch.optim.Adam(ensemble.parameters(), lr=1e-3, fused=True)
    decay = [1e-4] * (len(HIDDEN) + 1)
    members = [_MemberMLP(OBS + ACT, OBS) for _ in range(MEMBERS)]
    opts = [torch.optim.Adam(m.parameters(), lr=1e-3) for m in members]

    def batched():
        for _ in range(steps):
            loss = ensemble.loss(x, y, decay)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

    def looped():
        for _ in range(steps):
            for i, (m, o) in enumerate(zip(members, opts)):
                loss = m.loss(x[i], y[i], decay[0])
                o.zero_grad(set_to_none=True)
                loss.backward()
                o.step()

    batched(), looped()
    ours, loop = [], []
    for _ in range(reps):
        ours.append(_median_time(batched, 1))
        loop.append(_median_time(looped, 1))
    ours_rate, loop_rate = steps / statistics.median(ours), steps / statistics.median(loop)
    return {"batched ensemble steps/s": ours_rate, "member loop steps/s": loop_rate,
            "training speed-up": ours_rate / loop_rate}


TARGETS = {"scoring transitions/s": (60_000, ">="), "online overhead ratio": (1.25, "<="),
           "training speed-up": (1.4, ">=")}


def run(threads: int = 2, online_threads: int = 1) -> dict:
    """Run the three benchmarks; print every figure and, where the issue sets one, its target."""
    results = {"threads (scoring, training)": threads, "threads (online)": online_threads}
    torch.set_num_threads(threads)
    results |= bench_scoring()
    results |= bench_training()
    torch.set_num_threads(online_threads)
    results |= bench_online()
    # Context for the ratio: the fixed per-step cost (a 1 x 16 model: dispatch, not arithmetic), and the same
    # model monitoring 8 sub-envs at once, where that cost is shared.
    results |= bench_online(hidden=(16,))
    results |= bench_online(steps=250, envs=8)
    for key, value in results.items():
        line = f"{key:34s} {value:12.4g}" if isinstance(value, float) else f"{key:34s} {value!s:>12}"
        if key in TARGETS:
            target, op = TARGETS[key]
            ok = value >= target if op == ">=" else value <= target
            line += f"   target {op} {target:g}: {'met' if ok else 'NOT met'} (ratio to target {value / target:.2f})"
        print(line)
    return results


def register_cli(subparsers) -> None:
    p = subparsers.add_parser("bench-detector", help="scoring, online-overhead and training speed benchmarks")
    p.add_argument("--threads", type=int, default=2, help="torch threads for scoring and training")
    p.add_argument("--online-threads", type=int, default=1, help="torch threads for the rollout comparison")
    p.set_defaults(func=lambda a: run(a.threads, a.online_threads) and 0)
