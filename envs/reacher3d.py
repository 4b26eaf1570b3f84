"""Reacher3D: a seven-joint arm reaching a goal in 3-D, our own MuJoCo model of the paper's Reacher task.

The paper's Reacher (the PETS "Reacher3D" task) is a 3-D seven-joint arm with observation 17, action 7 and
episodes of 150 steps; gymnasium's Reacher-v5 is a planar two-link arm, on which a force along z, a body-mass
change and an action factor barely move the state. This env has the paper's sizes on a model we wrote
(``envs/assets/reacher3d.xml``): shoulder pan / lift / roll, elbow flex, forearm roll, wrist flex / roll, each a
motor with control in ``[-1, 1]``; gravity is on, so the policy holds the arm up and a heavier arm or a scaled
action moves it; the links do not collide.

- Observation (17): the 7 joint angles, the 7 joint velocities, the goal's position (x, y, z).
- Action (7): the motor controls in ``[-1, 1]``.
- Reward: ``-|fingertip - goal|^2 - 0.01 |action|^2``; never terminates; 150 steps (the registered time limit).
- Reset: joint angles and velocities uniform in ``+-0.1``; the goal uniform in a shell of radius 0.25-0.6 m around
  the shoulder, azimuth within +-1.2 rad of the arm's rest direction and elevation within +-0.6 rad.
- Dynamics: MuJoCo steps of 5 ms, 4 per env step (``dt`` 0.02 s). The goal is a mocap body, so its position is
  part of MuJoCo's state (``mj_getState``), which the visibility oracle (:mod:`torchrl_ood.oracle`) copies.

Importing this module registers the env with gymnasium as :data:`ENV_ID` (``make_env("reacher3d")`` imports it).

Example:
    >>> import torchrl_ood.envs.reacher3d
    >>> from torchrl.envs import GymEnv
    >>> env = GymEnv(ENV_ID)
    >>> env.observation_spec["observation"].shape, env.action_spec.shape
    (torch.Size([17]), torch.Size([7]))
"""
from __future__ import annotations

from pathlib import Path

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco import MujocoEnv

ENV_ID = "torchrl_ood/Reacher3D-v0"
"""The gymnasium id of :class:`Reacher3DEnv`."""
HORIZON = 150
"""The registered time limit (the paper's Reacher horizon)."""
MODEL_PATH = Path(__file__).resolve().parent / "assets" / "reacher3d.xml"
"""The MJCF of the arm."""


class Reacher3DEnv(MujocoEnv):
    """A seven-joint 3-D arm reaching a random goal (see the module docstring for spaces, reward and reset).

    Args:
        ctrl_cost_weight: weight of the squared action in the reward.
        reset_noise_scale: half-width of the uniform noise on the initial joint angles and velocities.
        goal_radius: the (min, max) distance of the goal from the shoulder, in m.
        goal_azimuth: the goal's largest azimuth from the arm's rest direction (+x), in rad.
        goal_elevation: the goal's largest elevation above or below the shoulder's horizontal plane, in rad.
        **kwargs: passed to ``MujocoEnv`` (``render_mode``, ``width``, ``height``, ...).

    Example:
        >>> import gymnasium as gym
        >>> env = gym.make(ENV_ID)
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, env.action_space.shape, env.spec.max_episode_steps
        ((17,), (7,), 150)
        >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        >>> bool(reward < 0), terminated
        (True, False)
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"], "render_fps": 50}

    def __init__(self, ctrl_cost_weight: float = 0.01, reset_noise_scale: float = 0.1,
                 goal_radius: tuple[float, float] = (0.25, 0.6), goal_azimuth: float = 1.2,
                 goal_elevation: float = 0.6, **kwargs):
        low, high = goal_radius
        if not 0 < low <= high:
            raise ValueError(f"goal_radius must be (min, max) with 0 < min <= max, got {goal_radius}")
        if ctrl_cost_weight < 0 or reset_noise_scale < 0 or goal_azimuth < 0 or goal_elevation < 0:
            raise ValueError("ctrl_cost_weight, reset_noise_scale, goal_azimuth and goal_elevation must be >= 0")
        self.ctrl_cost_weight = ctrl_cost_weight
        self.reset_noise_scale = reset_noise_scale
        self.goal_radius = (float(low), float(high))
        self.goal_azimuth = goal_azimuth
        self.goal_elevation = goal_elevation
        observation_space = spaces.Box(-np.inf, np.inf, shape=(17,), dtype=np.float64)
        camera = {"distance": 2.0, "elevation": -25.0, "azimuth": 150.0, "lookat": np.array([0.3, 0.0, -0.1])}
        super().__init__(str(MODEL_PATH), 4, observation_space, default_camera_config=camera, **kwargs)
        self._fingertip = self.model.body("fingertip").id
        self._shoulder = self.model.body("shoulder").id

    @property
    def goal(self) -> np.ndarray:
        """The goal's position (a copy)."""
        return self.data.mocap_pos[0].copy()

    def fingertip(self) -> np.ndarray:
        """The fingertip's position (a copy)."""
        return self.data.xpos[self._fingertip].copy()

    def step(self, action):
        self.do_simulation(action, self.frame_skip)
        distance = self.fingertip() - self.goal
        reward_dist = -float(distance @ distance)
        reward_ctrl = -self.ctrl_cost_weight * float(np.square(action).sum())
        info = {"distance": float(np.sqrt(-reward_dist)), "reward_dist": reward_dist, "reward_ctrl": reward_ctrl}
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), reward_dist + reward_ctrl, False, False, info

    def reset_model(self):
        noise = self.reset_noise_scale
        qpos = self.init_qpos + self.np_random.uniform(-noise, noise, size=self.model.nq)
        qvel = self.init_qvel + self.np_random.uniform(-noise, noise, size=self.model.nv)
        radius = self.np_random.uniform(*self.goal_radius)
        azimuth = self.np_random.uniform(-self.goal_azimuth, self.goal_azimuth)
        elevation = self.np_random.uniform(-self.goal_elevation, self.goal_elevation)
        direction = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                              np.sin(elevation)])
        self.data.mocap_pos[0] = self.model.body_pos[self._shoulder] + radius * direction
        self.set_state(qpos, qvel)  # also runs mj_forward: fingertip and goal positions are current
        return self._get_obs()

    def _get_obs(self):
        return np.concatenate([self.data.qpos, self.data.qvel, self.data.mocap_pos[0]])

    def _get_reset_info(self):
        return {"distance": float(np.linalg.norm(self.fingertip() - self.goal))}


if ENV_ID not in gymnasium.registry:
    gymnasium.register(ENV_ID, entry_point=f"{__name__}:Reacher3DEnv", max_episode_steps=HORIZON)
