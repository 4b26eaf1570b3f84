"""Reacher3D (torchrl_ood.envs.reacher3d): spaces, reward, seeding, and the paper's Reacher faults acting on it."""
import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs import GymEnv, check_env_specs

from torchrl_ood.envs import get_scenario, make_env
from torchrl_ood.envs.reacher3d import ENV_ID, HORIZON, MODEL_PATH, Reacher3DEnv
from torchrl_ood.oracle import oracle_rollout
from test_perturbations import ReplayPolicy

torch.set_num_threads(1)


class Holding:
    """Gravity compensation computed on a nominal copy of the model: the arm rests where it is. A resting policy is
    where Reacher-v5's mass and action-factor faults vanish (docs/perturbations.md)."""

    def __init__(self):
        self.model = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
        self.data = mujoco.MjData(self.model)

    def __call__(self, td):
        self.data.qpos[:] = td["observation"][:7].double().numpy()
        self.data.qvel[:] = 0
        mujoco.mj_forward(self.model, self.data)
        torque = self.data.qfrc_bias / self.model.actuator_gear[:, 0]
        return td.set("action", torch.as_tensor(torque, dtype=torch.float32))


def test_specs_sizes_and_horizon():
    check_env_specs(GymEnv(ENV_ID))
    env = make_env("reacher3d", seed=0)
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (17,) and env.action_spec.shape == (7,)
    assert env.action_spec.space.low.tolist() == [-1.0] * 7 and env.action_spec.space.high.tolist() == [1.0] * 7
    td = env.rollout(HORIZON + 50)
    assert len(td) == HORIZON == 150 and td["next", "truncated"][-1].item()
    assert not td["next", "terminated"].any()


def test_observation_layout_and_reward():
    env = gym.make(ENV_ID)
    obs, info = env.reset(seed=3)
    arm = env.unwrapped
    assert np.array_equal(obs, np.concatenate([arm.data.qpos, arm.data.qvel, arm.goal]))
    assert np.abs(obs[:14]).max() <= 0.1
    assert 0.25 <= np.linalg.norm(arm.goal - arm.data.xpos[arm.model.body("shoulder").id]) <= 0.6
    assert info["distance"] == pytest.approx(np.linalg.norm(arm.fingertip() - arm.goal))
    action = np.linspace(-1, 1, 7, dtype=np.float32)
    obs, reward, terminated, truncated, info = env.step(action)
    distance = arm.data.xpos[arm.model.body("fingertip").id] - obs[14:]
    assert reward == pytest.approx(-distance @ distance - 0.01 * float(action @ action))
    assert np.array_equal(obs[14:], arm.goal) and not terminated and not truncated


def test_seeded_rollouts_replay_exactly():
    actions = torch.rand(40, 7, generator=torch.Generator().manual_seed(0)) * 2 - 1

    def run(seed):
        return make_env("reacher3d", seed=seed).rollout(40, ReplayPolicy(actions))["next", "observation"]

    a, b, c = run(3), run(3), run(4)
    assert torch.equal(a, b)
    assert not torch.allclose(a[0, 14:], c[0, 14:])  # another seed, another goal


def test_the_resting_policy_holds_the_arm():
    td = make_env("reacher3d", seed=0).rollout(HORIZON, Holding())
    assert td["next", "observation"][:, 7:14].abs().max() < 0.05  # joint velocities, rad/s


@pytest.mark.parametrize("severity, least", [("minor", 1e-3), ("severe", 0.05)])
@pytest.mark.parametrize("scenario", ["body_mass", "action_factor", "force"])
def test_the_papers_faults_move_the_resting_arm(scenario, severity, least):
    """The faults that Reacher-v5 hides (a resting arm, a z force) change the next state of the 3-D arm at once:
    the oracle's effect is 0 before the onset (the goal, a mocap body, is part of the copied state) and above
    ``least`` on the first perturbed step (measured: minor 0.004-0.014, severe 0.14-0.22 rad/s)."""
    onset = 10
    env = make_env("reacher3d", scenario, severity, seed=1, injection=onset)
    run = oracle_rollout(env, Holding(), onset + 3)
    assert run.effect[:onset].abs().max() == 0
    assert run.label.tolist() == [False] * onset + [True] * 3
    assert run.effect[onset].abs().max() > least


def test_the_force_is_the_papers_and_pushes_down():
    assert get_scenario("reacher3d", "force", "severe").parameters == {"body": "forearm",
                                                                        "force": (0.0, 0.0, -5.0, 0.0, 0.0, 0.0)}
    run = oracle_rollout(make_env("reacher3d", "force", "severe", seed=1, injection=0), Holding(), 5)
    lift = run.effect[:, 8]  # shoulder_lift velocity: positive lifts the arm
    assert (lift < 0).all()


def test_bad_arguments():
    with pytest.raises(ValueError, match="goal_radius"):
        Reacher3DEnv(goal_radius=(0.6, 0.2))
    with pytest.raises(ValueError, match=">= 0"):
        Reacher3DEnv(ctrl_cost_weight=-1)
