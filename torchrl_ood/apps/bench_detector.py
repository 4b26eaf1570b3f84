"""Speed of PEDM and of any registered detector (``torchrl-ood bench-detector``), each figure printed with its
reference measured in the same run, each aim beside its target (met / NOT met), and the run's record as JSON.

1. batched scoring throughput (N = 4096 HalfCheetah-sized transitions, B = 5, 4 × 200 hidden, K = 200), also as a
   share of this CPU's fp32 matmul rate, and against a naive scorer that draws fresh normals per transition;
2. the online cost per step: ``env.rollout(1000)`` on HalfCheetah-v5 with the same policy (the shipped TD3 actor
   when there is one) plain, with a minimal TorchRL transform writing one entry, one writing OODTransform's
   three and one writing those and an attribution entry, and each of the last two also reading the paper-size
   model's weights once per step (the floors: each per-step aim is shown beside the floor of the entries its
   transform writes and, for the paper-size model, of its weights' traffic), with ``OODTransform`` of a 1 × 16
   and of the paper-size PEDM (each per-step backend), of ``fit_monitor``'s detector (ResidualDetector) on a
   1 × 16 and on the paper-size base, of every detector named in ``detectors``, and on a SerialEnv of 8 sub-envs
   (one batched monitor against the plain batched rollout); then each default CPU step scorer alone, warm and
   with the caches evicted before each call (:func:`bench_cold_scorers`);
   thread CPU time of every step, which other processes on a shared machine disturb less than wall time (the
   added cost: the median of the paired per-step differences);
3. ensemble training steps/s at batch 256 per member, batched ``[B, in, out]`` weights vs a Python loop over B
   separate MLPs, both with ``Adam(fused=True)``.

Scoring and training timings are medians over repetitions. The online ones are per step: every configuration
drives the same seeded env with the same deterministic actor, so step ``i`` of repetition ``r`` is the same physics
state in every configuration, and a configuration's added cost is the median over all (r, i) of its step time
minus the plain rollout's. Whole-rollout times were too noisy for the aims: on a shared 2-core machine one rollout's
thread CPU time varied by 2 x between repetitions, which moved a row's median or minimum by 0.1–0.2 ms between
runs. The compared configurations alternate within each repetition. The record
(``--out docs/data/performance.json``) generates the figures of the Detector speed page
(:func:`torchrl_ood.apps.performance_page.render`).

Example:
    >>> from torchrl_ood.apps.bench_detector import FLOOR3_WEIGHTS
    >>> FLOOR3_WEIGHTS
    "minimal TorchRL transform, OODTransform's three entries, the 5x4x200 ensemble's weights read once (floor)"
"""
from __future__ import annotations

import datetime
import functools
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torch.nn import functional as F
from torchrl.envs import SerialEnv

from torchrl_ood.apps.floor_transform import FloorTransform
from torchrl_ood.apps.performance_page import render
from torchrl_ood.data import Transitions
from torchrl_ood.detectors.base import OODDetector, init_param_names
from torchrl_ood.detectors.ensemble import GaussianEnsemble
from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.detectors.pedm_step import BACKENDS
from torchrl_ood.envs import make_env
from torchrl_ood.provenance import HostSteal, provenance
from torchrl_ood.trainers import load_policy, shipped_tasks
from torchrl_ood.trainers.loader import policy_sha256
from torchrl_ood.transforms.ood import OODTransform

OBS, ACT, HIDDEN, MEMBERS = 17, 6, (200, 200, 200, 200), 5


def _median_time(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _random_transitions() -> TensorDict:
    """[4, 64] random HalfCheetah-sized transitions (seeded): enough to fit a detector whose speed is measured."""
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(4, 64, OBS, generator=gen)
    return TensorDict({"observation": obs, "action": torch.rand(4, 64, ACT, generator=gen) * 2 - 1,
                       "next": {"observation": obs + 0.1 * torch.randn(obs.shape, generator=gen)}}, [4, 64])


def _random_detector(particles: int = 200, hidden=HIDDEN) -> PEDM:
    return PEDM.fit(_random_transitions(), hidden=hidden, members=MEMBERS, particles=particles, max_epochs=1,
                    progress=False)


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
    if "halfcheetah" in shipped_tasks():
        return load_policy("halfcheetah"), "shipped TD3 actor"
    net = nn.Sequential(nn.Linear(OBS, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, ACT), nn.Tanh())
    return TensorDictModule(net, ["observation"], ["action"]), "untrained 256x256 TD3-shaped actor"


def fit_registered(name: str) -> OODDetector:
    """Any registered detector class ``name`` fitted on small random HalfCheetah-shaped data (for timing only); one
    that needs a ``base`` detector gets the paper-size PEDM."""
    klass = OODDetector._registry.get(name)
    if klass is None:
        raise ValueError(f"unknown detector {name!r}; registered: {', '.join(sorted(OODDetector._registry))}")
    params = init_param_names(klass)
    quick = {k: v for k, v in {"max_epochs": 1, "progress": False}.items() if k in params}
    if "base" in params:  # a detector built on another one (ResidualDetector, SequentialDetector): the paper's PEDM
        quick["base"] = _random_detector()
    detector = klass.fit(_random_transitions(), **quick)
    detector.threshold_ = 1.0
    return detector


def _timed_rollouts(envs: dict, actor, steps: int, reps: int) -> dict[str, np.ndarray]:
    """Thread CPU seconds of every step [reps, steps] of ``env.rollout(steps)`` per env (the first includes the
    reset); the envs alternate within every repetition."""
    times = {name: [] for name in envs}
    with torch.no_grad():
        for env in envs.values():
            env.rollout(50, actor)
        for _ in range(reps):
            for name, env in envs.items():
                stamps = [time.thread_time()]
                env.rollout(steps, actor, break_when_any_done=False,
                            callback=lambda *_: stamps.append(time.thread_time()))
                times[name].append(np.diff(stamps))
    return {name: np.stack(t) for name, t in times.items()}


PAPER, SMALL = "5x4x200, K=200", "1x16"
FLOOR3 = "minimal TorchRL transform, OODTransform's three entries (floor)"
FLOOR4 = "minimal TorchRL transform, the three and an attribution entry (floor)"
_READ = ", the 5x4x200 ensemble's weights read once"
FLOOR3_WEIGHTS, FLOOR4_WEIGHTS = (floor.replace(" (floor)", f"{_READ} (floor)") for floor in (FLOOR3, FLOOR4))
FLOOR3_WEIGHTS64, FLOOR4_WEIGHTS64 = (floor.replace(" (floor)", f"{_READ} in float64 (floor)")
                                      for floor in (FLOOR3, FLOOR4))
#: the (three-entry, four-entry) floors' names by the dtype of the weights they read (None: no weights)
_FLOORS = {None: (FLOOR3, FLOOR4), np.float32: (FLOOR3_WEIGHTS, FLOOR4_WEIGHTS),
           np.float64: (FLOOR3_WEIGHTS64, FLOOR4_WEIGHTS64)}
MONITOR = "fit_monitor's detector (ResidualDetector)"


def _weights(detector: PEDM) -> np.ndarray:
    """Every parameter of the PEDM's ensemble as one float32 array (what its step scorer multiplies per step)."""
    return torch.cat([p.detach().reshape(-1) for p in detector.net.parameters()]).float().numpy()


def _monitor_detector(hidden) -> OODDetector:
    """``fit_monitor``'s detector class on a PEDM base of ``hidden`` (random data, timing only), built through the
    registry like any ``--detector``, so that the row measures whatever ResidualDetector is at run time."""
    detector = OODDetector._registry["ResidualDetector"].fit(_random_transitions(), base=_random_detector(hidden=hidden))
    detector.threshold_ = 1.0
    return detector


def _models() -> tuple[dict[str, PEDM], dict[str, OODDetector]]:
    """The timed models by size (:data:`SMALL`, :data:`PAPER`): PEDM and fit_monitor's detector on a PEDM base of
    that size, each with threshold 1 (random data, timing only)."""
    pedm = {SMALL: _random_detector(hidden=(16,)), PAPER: _random_detector()}
    for model in pedm.values():
        model.threshold_ = 1.0
    return pedm, {size: _monitor_detector(hidden) for size, hidden in ((SMALL, (16,)), (PAPER, HIDDEN))}


def _entry_floors(weights: np.ndarray | None = None) -> dict[str, FloorTransform]:
    """The floor transforms writing OODTransform's three entries and those and an attribution entry
    (:data:`FLOOR3`, :data:`FLOOR4`); with float32 or float64 ``weights``, the ones that also read them once per
    step, each its own copy (:data:`FLOOR3_WEIGHTS`, :data:`FLOOR4_WEIGHTS` or :data:`FLOOR3_WEIGHTS64`,
    :data:`FLOOR4_WEIGHTS64`)."""
    names = _FLOORS[None if weights is None else weights.dtype.type]
    entries = ("floor", "flag", "error")
    return {name: FloorTransform(entries, vectors, weights=None if weights is None else weights.copy())
            for name, vectors in zip(names, ((), ("attribution",)))}


def bench_online(steps: int = 1000, reps: int = 10, sub_envs: int = 8, sub_env_steps: int = 250,
                 detectors: dict[str, OODDetector] | None = None) -> list[dict]:
    """Rows of the online table: ``env.rollout`` of HalfCheetah-v5 plain, with the floor transform, with
    OODTransform of PEDM (each size and backend), of fit_monitor's detector (each base size) and of
    ``detectors``, and ``sub_envs`` sub-envs in a SerialEnv (one batched monitor) plain and monitored."""
    actor, _ = _actor()
    pedm, monitors = _models()
    weights = _weights(pedm[PAPER])
    single = {"plain": None, "minimal TorchRL transform (floor)": FloorTransform(), **_entry_floors(),
              **_entry_floors(weights)}
    for size, model in pedm.items():
        single |= {f"PEDM {size} [{backend}]": OODTransform(model, step_backend=backend) for backend in BACKENDS}
    single |= {f"{MONITOR}, base {size}": OODTransform(m) for size, m in monitors.items()}
    single |= {name: OODTransform(detector) for name, detector in (detectors or {}).items()}
    batched = {"plain": None, **_entry_floors(), **_entry_floors(weights), **_entry_floors(weights.astype(np.float64)),
               **{f"PEDM {PAPER} [{b}]": OODTransform(pedm[PAPER], step_backend=b) for b in BACKENDS},
               f"{MONITOR}, base {PAPER}": OODTransform(monitors[PAPER])}
    rows = []
    for n, cases, n_steps in ((1, single, steps), (sub_envs, batched, sub_env_steps)):
        def env(transform, n=n):
            if n == 1:
                base = make_env("halfcheetah", seed=0)
            else:  # seeded, so that every configuration steps the same states (the per-step pairing)
                base = SerialEnv(n, functools.partial(make_env, "halfcheetah"))
                base.set_seed(0)
            return base if transform is None else base.append_transform(transform)

        times = _timed_rollouts({name: env(t) for name, t in cases.items()}, actor, n_steps, reps)
        plain = float(np.median(times["plain"]))
        for name, seconds in times.items():
            added = float(np.median(seconds - times["plain"]))  # paired: the same step of the same repetition
            rows.append({"configuration": name, "sub-envs": n, "steps": n_steps,
                         "ms per step": float(np.median(seconds)) * 1e3, "ratio": (plain + added) / plain,
                         "added ms per step": added * 1e3,
                         "mean ms per step": float(seconds.mean()) * 1e3})
    return rows


def _eviction_bytes() -> int:
    """Twice this CPU's largest cache (sysfs), at least 64 MB: reading that much evicts what the caches held."""
    units = {"K": 2**10, "M": 2**20, "G": 2**30}
    sizes = [int(t[:-1]) * units[t[-1]] if t[-1] in units else int(t) for t in
             (f.read_text().strip() for f in Path("/sys/devices/system/cpu/cpu0/cache").glob("index*/size"))]
    return max(64 * 2**20, 2 * max(sizes, default=0))


def bench_cold_scorers(reps: int = 200) -> dict:
    """Thread CPU µs of one call of each default CPU step scorer (``step_scorer(torch.Size([]), "numpy")``: PEDM and
    fit_monitor's detector, each model size) on one transition: warm (back-to-back calls) and cold (each call
    right after a read of :func:`_eviction_bytes`, which evicts the caches as the env's step and the policy do in
    part in a rollout); the first row is the reference, one SIMD read of the paper-size ensemble's float32
    weights."""
    pedm, monitors = _models()
    calls = {"one SIMD read of the 5x4x200 ensemble's weights (reference)": functools.partial(np.max,
                                                                                              _weights(pedm[PAPER]))}
    s, a = torch.randn(OBS), torch.randn(ACT)
    for size in (PAPER, SMALL):
        for name, detector in ((f"PEDM {size} [numpy]", pedm[size]), (f"{MONITOR}, base {size}", monitors[size])):
            calls[name] = functools.partial(detector.step_scorer(torch.Size([]), backend="numpy"), s, a, s + 0.01)
    evict = np.ones(_eviction_bytes() // 8)
    rows = []
    for name, call in calls.items():
        call()
        warm, cold = [], []
        for _ in range(reps):
            start = time.thread_time()
            call()
            warm.append(time.thread_time() - start)
        for _ in range(reps):
            evict.max()
            start = time.thread_time()
            call()
            cold.append(time.thread_time() - start)
        rows.append({"call": name, "warm us": float(np.median(warm)) * 1e6, "cold us": float(np.median(cold)) * 1e6})
    return {"evicted MB": evict.nbytes / 2**20, "repetitions": reps, "rows": rows}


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
    opts = [torch.optim.Adam(m.parameters(), lr=1e-3, fused=True) for m in members]  # the same settings both sides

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


def _aims(scoring: dict, training: dict, online: list[dict]) -> list[dict]:
    """Each figure with its target (the issue that set it) and whether the printed figure meets it; a per-step
    aim also with ``floor``: the same run's added cost of the floor transform writing the same entries (PEDM:
    :data:`FLOOR3`, fit_monitor's detector, which also writes its attribution: :data:`FLOOR4`), for a paper-size
    model the one that also reads its weights once (:data:`FLOOR3_WEIGHTS`, :data:`FLOOR4_WEIGHTS`), for a
    sub-env ratio that floor transform's ratio on the same sub-envs, with the weights in the dtype that scorer
    reads there (PEDM float32, fit_monitor's detector float64: :data:`FLOOR4_WEIGHTS64`): the least any transform
    writing those entries, or scoring with those weights, adds (None where the run has no such row); a per-step
    aim also names its ``configuration`` and ``sub-envs`` (the online row it reads; None for the others)."""
    def online_row(configuration: str, sub_envs: int) -> dict | None:
        return next((r for r in online if r["configuration"] == configuration and r["sub-envs"] == sub_envs), None)

    def added(configuration: str) -> float | None:
        row = online_row(configuration, 1)
        return None if row is None else row["added ms per step"]

    figures = [("batched scoring: share of the fp32 matmul rate", scoring["share of matmul rate"], ">=", 0.50,
                "issues 19, 28", None, None, None)]
    for name, target, floor in ((f"{MONITOR}, base {PAPER}", 0.25, FLOOR4_WEIGHTS),
                                (f"{MONITOR}, base {SMALL}", 0.06, FLOOR4),
                                *((f"PEDM {PAPER} [{b}]", 0.20, FLOOR3_WEIGHTS) for b in BACKENDS),
                                *((f"PEDM {SMALL} [{b}]", 0.06, FLOOR3) for b in BACKENDS)):
        figures.append((f"{name}: added ms per step", added(name), "<=", target, "issue 28", added(floor), name, 1))
    sub_envs = next(r["sub-envs"] for r in online if r["sub-envs"] > 1)
    for name, floor in ((f"{MONITOR}, base {PAPER}", FLOOR4_WEIGHTS64),
                        *((f"PEDM {PAPER} [{b}]", FLOOR3_WEIGHTS) for b in BACKENDS)):
        below = online_row(floor, sub_envs)
        figures.append((f"{name}, {sub_envs} sub-envs: ratio to the plain batched rollout",
                        online_row(name, sub_envs)["ratio"], "<=", 1.15, "issue 28", below and below["ratio"], name,
                        sub_envs))
    figures += [("batched scoring transitions/s", scoring["scoring transitions/s"], ">=", 60_000, "issue 2", None,
                 None, None),
                ("ensemble training speed-up", training["training speed-up"], ">=", 1.4, "issue 2", None, None, None)]
    return [{"figure": name, "value": value, "op": op, "target": target, "source": source,
             "met": bool(value >= target if op == ">=" else value <= target), "floor": below,
             "configuration": configuration, "sub-envs": n}
            for name, value, op, target, source, below, configuration, n in figures]


def _machine(threads: int, online_threads: int, note: str) -> str:
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor()) if Path("/proc/cpuinfo").exists() \
        else platform.processor()
    text = (f"{cpu}, {os.cpu_count()} cores, {platform.system()}; torch {torch.__version__}, {threads} torch "
            f"thread(s) for scoring and training, {online_threads} online")
    return f"{text}; {note}" if note else text


def run(threads: int = 2, online_threads: int = 1, reps: int = 10, detectors=(), out: str | None = None,
        note: str = "") -> dict:
    """Run the benchmarks; print every figure and each aim (met / NOT met); write the record to ``out``."""
    load_start = os.getloadavg()[0]
    extra = {name: fit_registered(name) for name in detectors}
    with HostSteal() as steal:
        torch.set_num_threads(threads)
        scoring, training = bench_scoring(), bench_training()
        torch.set_num_threads(online_threads)
        online = bench_online(reps=reps, detectors=extra)
        scorers = bench_cold_scorers()
    stolen = "not measured" if steal.share is None else f"{steal.share:.1%}"
    actor_name = _actor()[1]
    data = {"command": " ".join(["torchrl-ood", "bench-detector", *sys.argv[2:]]) if sys.argv[1:2] == ["bench-detector"]
            else f"torchrl_ood.apps.bench_detector.run(threads={threads}, online_threads={online_threads})",
            "machine": f"{_machine(threads, online_threads, note)}; 1-min load average {load_start:.1f} at the "
                       f"start, {os.getloadavg()[0]:.1f} at the end; hypervisor steal {stolen} of the busy CPU "
                       "time during the run",
            "host steal share": steal.share,
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "config": {"task": "HalfCheetah-v5", "policy": actor_name, "online steps": 1000, "sub-env steps": 250,
                       "repetitions": reps, "clock (online)": "thread CPU time", "statistic (online)": "median per step; added: median of paired per-step differences",
                       "clock (scoring, training)": "wall",
                       "scoring batch": 4096, "models": "PEDM 5 members, 4x200 or 1x16 hidden, K=200 particles, "
                       "fitted 1 epoch on random HalfCheetah-sized data (timing only); fit_monitor's detector "
                       "(ResidualDetector) on each as its base", "detectors": list(detectors)},
            "seeds": {"environments": 0, "detector fit": 0, "noise bank": 1}, "provenance": provenance(),
            "policies": {"halfcheetah": policy_sha256("halfcheetah")} if actor_name == "shipped TD3 actor" else {},
            "renderer": "torchrl_ood.apps.performance_page:render",
            "scoring": scoring, "training": training, "online": online, "scorers": scorers,
            "aims": _aims(scoring, training, online)}
    print(render(data))
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(data, indent=1) + "\n")
    return data


def _cli(args) -> int:
    run(args.threads, args.online_threads, args.reps, args.detector, args.out, args.note)
    return 0


def register_cli(subparsers) -> None:
    """Add ``bench-detector`` to the ``torchrl-ood`` command line."""
    p = subparsers.add_parser("bench-detector", help="scoring, online-overhead and training speed benchmarks")
    p.add_argument("--threads", type=int, default=2, help="torch threads for scoring and training")
    p.add_argument("--online-threads", type=int, default=1, help="torch threads for the rollout comparison")
    p.add_argument("--reps", type=int, default=10,
                   help="repetitions of each rollout (the online rows are medians over every step)")
    p.add_argument("--detector", action="append", default=[], metavar="NAME",
                   help="also time OODTransform of this registered detector class (repeatable), fitted briefly")
    p.add_argument("--out", default=None, help="write the run's record as JSON here (docs: docs/data/performance.json)")
    p.add_argument("--note", default="", help="added to the record's machine description (e.g. what else ran)")
    p.set_defaults(func=_cli)
