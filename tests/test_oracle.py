"""The visibility oracle (torchrl_ood.oracle): the nominal counterfactual of every step, from the saved MuJoCo state.

Mutations these tests catch (seen failing while writing them): restoring only qpos, or the integration state
without qvel (effect ~1e-2 on a nominal env); restoring without ``mj_forward`` (dm-control's step starts with
``mj_step2`` and needs the derived quantities: 0.3-0.6 on dm reacher / cheetah); not copying the episode's model
fields into the copy (dm reacher's target is a model field randomised at reset: 0.1).
"""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs import GymEnv, TransformedEnv

import torchrl_ood.oracle as oracle
from torchrl_ood.cli import main
from torchrl_ood.envs import make_env
from torchrl_ood.oracle import OracleRollout, nominal_copy, oracle_rollout, scenario_visibility, step_change_spread
from torchrl_ood.transforms import ExternalForce, InjectionSchedule, SensorNoise, mujoco_physics

torch.set_num_threads(1)


@pytest.fixture
def scrambled(monkeypatch):
    """Scramble the copy's whole state before each restore, so that only what the restore writes can agree."""
    real = oracle._restore
    rng = np.random.default_rng(0)

    def restore(state, model, data, perturbations):
        data.qpos[:] += rng.normal(size=model.nq)
        data.qvel[:] = rng.normal(size=model.nv)
        data.qacc_warmstart[:] = rng.normal(size=model.nv)
        data.act[:] = rng.normal(size=model.na)
        data.time = 123.0
        real(state, model, data, perturbations)

    monkeypatch.setattr(oracle, "_restore", restore)


@pytest.mark.parametrize("task", ["reacher", "halfcheetah", "dm-reacher", "dm-cartpole"])
def test_nominal_env_has_zero_effect(task, scrambled):
    run = oracle_rollout(make_env(task, seed=0), None, 25)
    assert len(run.label) == 25 and not run.label.any()
    assert run.effect.abs().max().item() <= 1e-9


@pytest.mark.parametrize("task, mutation", [("reacher", "qpos"), ("dm-cheetah", "qvel"), ("dm-reacher", "forward"),
                                            ("dm-reacher", "sync")])
def test_an_incomplete_restore_is_caught(task, mutation, monkeypatch):
    if mutation in ("qpos", "qvel"):
        full = int(mujoco.mjtState.mjSTATE_INTEGRATION)
        sig = int(mujoco.mjtState.mjSTATE_QPOS) if mutation == "qpos" else full & ~int(mujoco.mjtState.mjSTATE_QVEL)
        monkeypatch.setattr(oracle, "_STATE", sig)
    elif mutation == "forward":
        monkeypatch.setattr(oracle, "_restore", lambda s, m, d, p: mujoco.mj_setState(m, d, s, oracle._STATE))
    else:
        monkeypatch.setattr(oracle, "_sync_model", lambda *args: None)
    assert oracle_rollout(make_env(task, seed=0), None, 25).effect.abs().max().item() > 1e-4


@pytest.mark.parametrize("task, scenario", [("reacher", "body_mass"), ("cartpole", "action_factor"),
                                            ("dm-cartpole", "body_mass")])
def test_a_fault_acts_from_its_onset(task, scenario):
    env = make_env(task, scenario, "severe", seed=0, injection=6)
    push = torch.full(env.action_spec.shape, 0.1)  # a small constant action: cartpole stays up for these steps
    run = oracle_rollout(env, lambda td: td.set("action", push.clone()), 15)
    size = run.effect.abs().amax(-1)
    assert run.label.tolist() == [False] * 6 + [True] * (len(run.label) - 6)
    assert size[:6].max().item() == 0.0
    assert (size[6:] > 1e-6).all(), size


def test_a_sensor_offset_is_its_effect():
    offset = SensorNoise(mean=0.3, std=0.0, dims=[2], seed=0, schedule=InjectionSchedule(step=3))
    env = TransformedEnv(GymEnv("InvertedPendulum-v5"), offset)
    still = lambda td: td.set("action", torch.zeros(1))  # noqa: E731  (the pole stays up for these steps)
    run = oracle_rollout(env, still, 8)
    assert torch.allclose(run.effect[3:, 2], torch.full((5,), 0.3, dtype=torch.float64), atol=1e-6)
    assert run.effect[:3].abs().max() == 0 and run.effect[:, [0, 1, 3]].abs().max() == 0


def test_an_external_force_acts_where_joints_can_move():
    """Reacher-v5 is planar: an in-plane force moves the arm, a z force (the paper's Reacher3D one) moves nothing."""
    still = lambda td: td.set("action", torch.zeros(2))  # noqa: E731  (random actions made it order-dependent)

    def run(force):
        env = TransformedEnv(GymEnv("Reacher-v5"), ExternalForce("body1", force, schedule=InjectionSchedule(step=2)))
        env.set_seed(0)
        return oracle_rollout(env, still, 10).effect.abs().amax(-1)

    in_plane, along_z = run((0, -5, 0, 0, 0, 0)), run((0, 0, 5, 0, 0, 0))
    assert in_plane[:2].max() == 0 and (in_plane[2:] > 1e-6).all()
    assert along_z.max() <= 1e-9


def test_the_copy_is_nominal_and_separate():
    env = make_env("reacher", "body_mass", "severe", seed=0, injection=0)
    copy = nominal_copy(env)
    env.reset(), copy.reset()
    (model, data), (cmodel, cdata) = mujoco_physics(env), mujoco_physics(copy)
    assert data is not cdata and model.body_mass.sum() == pytest.approx(1.5 * cmodel.body_mass.sum())
    assert "ood_label" not in copy.observation_spec.keys()


def test_units_and_summary():
    runs = [OracleRollout(torch.zeros(4, 2), torch.tensor([[0.0, 0], [0, 0], [3, 0], [0.5, 0]]), torch.zeros(4, 2),
                          torch.tensor([False, False, True, True])),
            OracleRollout(torch.zeros(2, 2), torch.zeros(2, 2), torch.zeros(2, 2), torch.tensor([False, False]))]
    summary = scenario_visibility(runs, torch.tensor([1.0, 1.0]))
    assert summary["visibility"] == 0.5 and summary["scaled_effect"] == 1.75 and summary["pre_onset_max"] == 0
    assert math.isnan(summary["episodes"][1])
    assert runs[0].scaled_effect(torch.ones(2), "rms")[2].item() == pytest.approx(3 / math.sqrt(2))
    with pytest.raises(ValueError, match="reduce"):
        runs[0].scaled_effect(torch.ones(2), "mean")
    spread = step_change_spread(make_env("cartpole", seed=0).rollout(10, break_when_any_done=False))
    assert spread.shape == (4,) and (spread > 0).all()


def test_an_env_without_mujoco_is_refused():
    with pytest.raises(ValueError, match="GymEnv or a DMControlEnv"):
        oracle_rollout(GymEnv("Pendulum-v1"), None, 3)


def test_visibility_command_prints_a_table(capsys, tmp_path):
    out = tmp_path / "v.json"
    assert main(["visibility", "--task", "cartpole", "--episodes", "1", "--policy", "random",
                 "--scenario", "sensor_calibration", "--unit", "linear", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "sensor_calibration" in printed and "visibility" in printed
    assert out.read_text().count('"scenario"') == 1
