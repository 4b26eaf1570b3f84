"""Collect the episodes of the alarm measurement (``docs/data/alarm.json``, computed from them by ``measure.py``).

Cached per cell and resumable. This script is committed beside the data; the episodes it writes (under ``ROOT``,
``/work/runs/alarm/episodes``) are not, so ``measure.py`` can only be rerun after collecting them again.

usage: collect.py TASK POLICY [conditions...]
POLICY: shipped | random | noisy (shipped + N(0, 0.3) action noise) | slow (random, smoothed)
condition: nominal-train | nominal-cal | nominal-test | SCENARIO-SEVERITY | custom:NAME
"""
import os, sys, time, zlib
os.environ.setdefault("OMP_NUM_THREADS", "1")
import torch
torch.set_num_threads(1)
from pathlib import Path
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv, Compose
from torchrl_ood.envs import get_task, make_env
from torchrl_ood.envs.scenarios import Scenario, list_scenarios
from torchrl_ood.evaluation import run_episode
from torchrl_ood.transforms import InjectionSchedule, ActionFactor, BodyMassFactor

ROOT = Path("/work/runs/alarm/episodes")
COUNTS = {"nominal-train": 20, "nominal-cal": 40, "nominal-test": 40}
SEVERE_N, MINOR_N = 20, 10
# faults the suite does not contain (held-out check)
CUSTOM = {"weak_actuator": lambda: ("action_factor", {"factor": 0.5}),
          "heavy_body": lambda: ("body_mass", {"factor": 2.0})}


class Noisy(torch.nn.Module):
    def __init__(self, actor, std, low, high):
        super().__init__(); self.actor, self.std, self.low, self.high = actor, std, low, high
    def forward(self, td):
        td = self.actor(td)
        a = td["action"] + self.std * torch.randn_like(td["action"])
        td["action"] = torch.maximum(torch.minimum(a, self.high), self.low)
        return td


class Smooth(torch.nn.Module):
    """Random actions low-pass filtered (a slow, smooth 'policy')."""
    def __init__(self, low, high):
        super().__init__(); self.low, self.high, self.prev = low, high, None
    def forward(self, td):
        u = self.low + (self.high - self.low) * torch.rand_like(self.low)
        if self.prev is None or td.get("step_count", None) is not None and int(td["step_count"].max()) == 0:
            self.prev = torch.zeros_like(u)
        self.prev = 0.9 * self.prev + 0.1 * u
        td["action"] = self.prev.clone()
        return td


def make_policy(task, policy, env):
    spec = env.action_spec
    low, high = spec.space.low.float(), spec.space.high.float()
    if policy == "random":
        return None
    if policy == "slow":
        return Smooth(low, high)
    from torchrl_ood.trainers import load_policy
    actor = load_policy(task)
    if policy == "shipped":
        return actor
    if policy == "noisy":
        return Noisy(actor, 0.3 * (high - low) / 2, low, high)
    raise ValueError(policy)


def env_for(task, condition, seed):
    if condition.startswith("nominal"):
        return make_env(task, seed=seed)
    horizon = get_task(task).horizon
    sched = InjectionSchedule(low=2, horizon=horizon, seed=seed)
    if condition.startswith("custom:"):
        name, params = CUSTOM[condition[7:]]()
        spec = Scenario(task, name, "severe", params, "")
        base = make_env(task, seed=seed)
        env = TransformedEnv(TransformedEnv(base, spec.build(sched, seed=seed), auto_unwrap=False), Compose(), auto_unwrap=False)
        env.set_seed(seed)
        return env
    scenario, severity = condition.rsplit("-", 1)
    return make_env(task, scenario, severity, seed=seed, injection=sched)


def count(condition):
    if condition in COUNTS:
        return COUNTS[condition]
    return MINOR_N if condition.endswith("-minor") else SEVERE_N


def collect(task, policy, condition):
    path = ROOT / task / policy / f"{condition.replace(':', '_')}.pt"
    if path.exists():
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    horizon = get_task(task).horizon
    runs, t0 = [], time.time()
    keep = ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"), ("next", "ood_label"))
    for i in range(count(condition)):
        seed = zlib.crc32(f"alarm/{task}/{policy}/{condition}/{i}".encode()) % (2**31)
        torch.manual_seed(seed)
        env = env_for(task, condition, seed)
        pol = make_policy(task, policy, env)
        ep = run_episode(env, pol, horizon)
        if ("next", "ood_label") not in ep.keys(True):
            ep.set(("next", "ood_label"), torch.zeros(*ep.batch_size, 1, dtype=torch.bool))
        ep = ep.select(*keep)
        ep.set(("collector", "traj_ids"), torch.full(ep.batch_size, i, dtype=torch.long))
        runs.append(ep)
        env.close()
    data = torch.cat(runs)
    torch.save(data, str(path) + ".tmp")
    os.replace(str(path) + ".tmp", path)
    print(f"{task} {policy} {condition}: {len(runs)} episodes, {data.numel()} steps, {time.time()-t0:.0f}s", flush=True)


def default_conditions(task):
    conds = list(COUNTS)
    for s in list_scenarios(task):
        conds.append(f"{s.scenario}-{s.severity}")
    return conds


if __name__ == "__main__":
    task, policy, *conds = sys.argv[1:]
    for c in conds or default_conditions(task):
        collect(task, policy, c)
