"""The task suite's scenarios: tables, make_env, every physical scenario acts, sensor scenarios, CLI."""
import argparse
import json
from pathlib import Path

import pytest
import torch
from torchrl.envs import Transform, TransformedEnv, check_env_specs

from torchrl_ood.apps.scenarios import register_cli
from torchrl_ood.envs import TASKS, get_scenario, list_scenarios, make_env
from torchrl_ood.envs.scenarios import SEMANTIC_SCENARIOS, SENSOR_SCENARIOS, scenarios_markdown
from torchrl_ood.transforms import ExternalForce, InjectionSchedule
from test_perturbations import ReplayPolicy

torch.set_num_threads(1)

STEPS = 50
MIN_DEVIATION = 1e-5  # smallest measured: reacher body_mass minor, 3e-5 (docs/perturbations.md)


_ACTION_DIM = {"cartpole": 1, "halfcheetah": 6, "pusher": 7, "reacher": 2, "dm-cartpole": 1, "dm-cheetah": 6,
               "dm-reacher": 2, "hopper": 3, "walker2d": 6, "ant": 8, "reacher3d": 7}


def actions_for(task, n=STEPS):
    g = torch.Generator().manual_seed(1)
    return (torch.rand(n, _ACTION_DIM[task], generator=g) * 2 - 1) * 0.3


_NOMINAL: dict[str, torch.Tensor] = {}


def nominal_obs(task):
    if task not in _NOMINAL:
        env = make_env(task, seed=0)
        _NOMINAL[task] = env.rollout(STEPS, ReplayPolicy(actions_for(task)))["next", "observation"]
    return _NOMINAL[task]


def deviation(task, env):
    """Largest |obs - nominal obs| over the first 50 steps (or until either episode ends), same seed and actions."""
    env.set_seed(0)
    obs = env.rollout(STEPS, ReplayPolicy(actions_for(task)))["next", "observation"]
    ref = nominal_obs(task)
    n = min(len(obs), len(ref))
    return (obs[:n] - ref[:n]).abs().max().item()


PHYSICAL = [s for s in list_scenarios() if s.kind != "sensor"]


def test_action_dims():
    assert all(make_env(t).action_spec.shape[-1] == d for t, d in _ACTION_DIM.items())


def test_tables_complete():
    semantic = [t for t, task in TASKS.items() if "semantic" in task.tags]
    sensor = [t for t, task in TASKS.items() if "sensor" in task.tags]
    assert set(semantic) == {"cartpole", "halfcheetah", "pusher", "reacher", "dm-cartpole", "dm-cheetah",
                             "dm-reacher", "hopper", "reacher3d"}
    assert set(sensor) == {"cartpole", "halfcheetah", "hopper", "walker2d", "ant", "reacher3d"}
    for t in semantic:
        for s in SEMANTIC_SCENARIOS:
            assert {x.severity for x in list_scenarios(t, s)} == {"minor", "severe"}
    for t in sensor:
        for s in SENSOR_SCENARIOS:
            assert [x.severity for x in list_scenarios(t, s)] == ["severe"]
    assert len(list_scenarios()) == 9 * 5 * 2 + 6 * 4
    assert get_scenario("halfcheetah", "force", "severe").parameters == {"body": "ffoot",
                                                                          "force": (-15.0, 0, 0, 0, 0, 0)}
    assert get_scenario("pusher", "body_mass", "severe").parameters == {"factor": 2.0}
    assert get_scenario("hopper", "force", "severe").parameters == {"body": "torso", "force": (-15.0, 0, 0, 0, 0, 0)}
    assert get_scenario("ant", "sensor_drift").parameters == {"c": 10000.0}
    assert get_scenario("walker2d", "sensor_noise").parameters == {"mean": 0.0, "std": 0.12}


@pytest.mark.parametrize("s", PHYSICAL, ids=lambda s: f"{s.task}-{s.scenario}-{s.severity}")
def test_every_physical_scenario_moves_the_trajectory(s):
    env = make_env(s.task, s.scenario, s.severity, seed=0, injection=0)
    assert deviation(s.task, env) > MIN_DEVIATION


def test_a_force_along_a_locked_axis_is_caught():
    """The check above catches a scenario that cannot act: the paper's z force on planar Reacher-v5."""
    env = TransformedEnv(make_env("reacher"), ExternalForce("body1", (0, 0, -5, 0, 0, 0)), auto_unwrap=False)
    assert deviation("reacher", env) < MIN_DEVIATION


@pytest.mark.parametrize("s", [s for s in list_scenarios() if s.kind == "sensor"],
                         ids=lambda s: f"{s.task}-{s.scenario}")
def test_sensor_scenarios_corrupt_a_third_after_onset(s):
    onset = 3
    env = make_env(s.task, s.scenario, s.severity, seed=0, injection=onset)
    env.set_seed(0)
    out = env.rollout(8, ReplayPolicy(actions_for(s.task, 8)))
    obs, ref = out["next", "observation"], nominal_obs(s.task)[: len(out)]
    assert torch.equal(obs[:onset], ref[:onset])
    dims = obs.shape[-1]
    changed = (obs[onset:] != ref[onset:]).any(0)
    assert 0 < changed.sum() <= max(1, round(dims / 3))
    assert out["next", "ood_label"][:, 0].tolist() == [False] * onset + [True] * (len(out) - onset)


@pytest.mark.parametrize("task, scenario", [("halfcheetah", "body_mass"), ("dm-reacher", "force"),
                                            ("pusher", "action_noise"), ("ant", "sensor_noise")])
def test_specs_and_composition(task, scenario):
    env = make_env(task, scenario, seed=0)
    check_env_specs(env)
    # what a user appends lands above the perturbation: it sees the policy's action
    assert len(env.transform) == 0
    actions = actions_for(task, 5)
    env.set_seed(0)
    assert torch.equal(env.rollout(5, ReplayPolicy(actions))["action"], actions)


def test_default_injection_is_uniform_and_seeded():
    onsets = []
    for seed in range(8):
        env = make_env("pusher", "action_offset", seed=seed)
        env.reset()
        onsets.append(env.base_env.transform.onset.item())
        again = make_env("pusher", "action_offset", seed=seed)
        again.reset()
        assert again.base_env.transform.onset.item() == onsets[-1]
    assert all(2 <= o < 150 for o in onsets) and len(set(onsets)) > 1


def test_injection_schedule_with_magnitude():
    env = make_env("halfcheetah", "action_offset", injection=InjectionSchedule(step=0, magnitude=0.0), seed=0)
    assert deviation("halfcheetah", env) == 0.0


def test_nominal_env_unchanged():
    env = make_env("halfcheetah", seed=0)
    assert "ood_label" not in env.observation_spec.keys()
    assert torch.equal(env.rollout(STEPS, ReplayPolicy(actions_for("halfcheetah")))["next", "observation"],
                       nominal_obs("halfcheetah"))
    assert "ood_label" not in make_env("halfcheetah", "nominal").observation_spec.keys()


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(task="cheetah"), ValueError, "valid tasks: cartpole, halfcheetah"),
        (dict(task="halfcheetah", scenario="wind"), ValueError, "valid scenarios: body_mass, action_factor"),
        (dict(task="walker2d", scenario="force"), ValueError, "valid scenarios: sensor_noise"),
        (dict(task="hopper", scenario="wind"), ValueError, "valid scenarios: body_mass, action_factor"),
        (dict(task="pusher", scenario="force", severity="extreme"), ValueError, "valid severities: minor, severe"),
        (dict(task="halfcheetah", scenario=0), TypeError, "seed="),
        (dict(task="halfcheetah", injection=5), ValueError, "needs a scenario"),
    ],
)
def test_make_env_bad_input(kwargs, error, match):
    with pytest.raises(error, match=match):
        make_env(**kwargs)


def test_cli_lists_every_scenario(capsys):
    parser = argparse.ArgumentParser()
    register_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["scenarios", "--json"])
    assert args.func(args) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == len(list_scenarios())
    args = parser.parse_args(["scenarios", "--task", "reacher", "--severity", "severe"])
    args.func(args)
    out = capsys.readouterr().out
    assert "force" in out and "body1" in out and "(0.0, -5.0, 0.0, 0.0, 0.0, 0.0)" in out


def test_docs_page_lists_the_catalogue():
    page = Path(__file__).resolve().parents[1] / "docs" / "perturbations.md"
    assert scenarios_markdown() in page.read_text()


def test_seeded_scenario_rollouts_replay_exactly():
    def run(seed):
        env = make_env("pusher", "action_noise", seed=seed)
        torch.manual_seed(seed)
        return env.rollout(300, break_when_any_done=False)  # two episodes, each with its own drawn onset

    a, b, c = run(3), run(3), run(4)
    for key in [("next", "observation"), ("next", "ood_label"), "action"]:
        assert torch.equal(a[key], b[key])
    assert not torch.equal(a["next", "ood_label"], c["next", "ood_label"])
    first, second = a["next", "ood_label"][:150, 0], a["next", "ood_label"][150:, 0]
    assert first.any() and second.any() and not torch.equal(first, second)


class ActionRecorder(Transform):
    """Records the action its _step sees: what an OODTransform in its place would score."""

    def __init__(self):
        super().__init__()
        self.seen = []

    def _step(self, tensordict, next_tensordict):
        self.seen.append(tensordict["action"].clone())
        return next_tensordict


@pytest.mark.parametrize("scenario", ["action_offset", "action_factor", "action_noise"])
def test_appended_monitor_sees_the_policy_action(scenario):
    env = make_env("halfcheetah", scenario, seed=0, injection=0)
    recorder = ActionRecorder()
    env.append_transform(recorder)
    actions = actions_for("halfcheetah", 10)
    out = env.rollout(10, ReplayPolicy(actions))
    assert torch.equal(torch.stack(recorder.seen), actions)
    assert torch.equal(out["action"], actions)
    assert out["next", "ood_label"].all()
    assert (out["next", "observation"] != nominal_obs("halfcheetah")[:10]).any()  # the physics got another action


def test_with_the_ood_transform(fitted_pedm):
    from torchrl_ood import OODTransform

    env = make_env("cartpole", "action_offset", seed=0, injection=3).append_transform(OODTransform(fitted_pedm))
    check_env_specs(env)
    out = env.rollout(10, ReplayPolicy(actions_for("cartpole", 10)))
    assert {"ood_label", "ood_score", "ood_flag"} <= set(out["next"].keys())
    assert out["next", "ood_label"][:3].sum() == 0 and out["next", "ood_label"][3:].all()
