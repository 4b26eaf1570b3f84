"""FallbackPolicy: exact switching steps per mode, per-sub-env state under partial resets, rollout and Collector,
spec checks, fail-safe takeover, and the stock fallbacks."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import Bounded
from torchrl.envs import InitTracker, SerialEnv, TransformedEnv, step_mdp

from torchrl_ood import OODTransform
from torchrl_ood.detectors.base import OODDetector
from torchrl_ood.envs import make_env
from torchrl_ood.fallback import DampingFallback, FallbackPolicy, HoldLastAction, NeutralAction

SPEC = Bounded(-3.0, 3.0, shape=(1,))


class ScriptedDetector(OODDetector):
    """Scores transition t of sub-env i's current episode with ``table[i, t]`` (threshold 0.5); raises at
    ``raise_at`` steps if given."""

    def __init__(self, table=None, raise_at=None):
        super().__init__()
        self.table, self.raise_at = table, raise_at
        self.observation_dim_, self.action_dim_, self.threshold_ = 4, 1, 0.5

    def init_state(self, batch_shape):
        return torch.zeros(batch_shape, dtype=torch.long)

    def reset_state(self, state, mask):
        return torch.where(mask, 0, state)

    def _score_step(self, data, state):
        t = state.reshape(-1)
        if self.raise_at is not None and (t == self.raise_at).any():
            raise RuntimeError("detector broke")
        score = self.table[torch.arange(t.numel()), t.clamp(max=self.table.shape[1] - 1)].float()
        return score, state + 1


def constant_policy(value=0.5):
    return TensorDictModule(lambda o: torch.full((*o.shape[:-1], 1), value), in_keys=["observation"],
                            out_keys=["action"])


def monitored(table, batch=None, **kw):
    factory = lambda: make_env("cartpole")  # noqa: E731
    base = factory() if batch is None else SerialEnv(batch, factory)
    env = TransformedEnv(base, OODTransform(ScriptedDetector(table, **kw)), auto_unwrap=False)
    env.append_transform(InitTracker())
    env.set_seed(0)
    return env


def reference(flags, inits, mode, n=1, m=1):
    """Plain-Python switching of one sub-env's flag / is_init sequence."""
    out, active, run = [], False, 0
    for flag, init in zip(flags, inits):
        if init:
            active, run = False, 0
        if mode == "immediate":
            active = flag
        elif mode == "latch":
            run = run + 1 if flag and not active else 0
            active = active or run >= n
        else:
            run = run + 1 if (flag != active) else 0
            if run >= (m if active else n):
                active, run = not active, 0
        out.append(active)
    return out


def drive(policy, flags, inits=None):
    """Feed a scripted [T] flag sequence (one env, no batch) and return fallback_active per step."""
    inits = inits or [t == 0 for t in range(len(flags))]
    out = []
    for flag, init in zip(flags, inits):
        td = TensorDict(observation=torch.ones(4), ood_flag=torch.tensor([flag]), is_init=torch.tensor([init]))
        out.append(bool(policy(td)["fallback_active"]))
    return out


FLAGS = [False, True, False, True, True, False, False, False, True, True, True, False, False, False, False]


@pytest.mark.parametrize("mode,n,m,expected_on", [
    ("immediate", 1, 1, [1, 3, 4, 8, 9, 10]),
    ("latch", 1, 1, list(range(1, 15))),
    ("latch", 2, 1, list(range(4, 15))),  # the isolated flag at 1 does not latch (issue 18)
    ("latch", 3, 1, list(range(10, 15))),
    ("hysteresis", 2, 3, [4, 5, 6, 9, 10, 11, 12]),
])
def test_switches_at_exactly_the_expected_steps(mode, n, m, expected_on):
    policy = FallbackPolicy(constant_policy(), NeutralAction(SPEC), mode=mode, n=n, m=m, action_spec=SPEC)
    active = drive(policy, FLAGS)
    assert [t for t, a in enumerate(active) if a] == expected_on
    assert active == reference(FLAGS, [t == 0 for t in range(len(FLAGS))], mode, n, m)


def test_episode_restart_clears_latch_and_hysteresis_counters():
    inits = [t in (0, 6) for t in range(len(FLAGS))]
    for mode, n, m in [("latch", 1, 1), ("hysteresis", 2, 2)]:
        policy = FallbackPolicy(constant_policy(), NeutralAction(SPEC), mode=mode, n=n, m=m, action_spec=SPEC)
        assert drive(policy, FLAGS, inits) == reference(FLAGS, inits, mode, n, m)
    latch = FallbackPolicy(constant_policy(), NeutralAction(SPEC), mode="latch", action_spec=SPEC)
    assert drive(latch, FLAGS, inits)[5:9] == [True, False, False, True]  # restart at 6, new flag at 8


def test_action_comes_from_the_fallback_exactly_when_active_and_on_switch_sees_the_step():
    seen = []
    policy = FallbackPolicy(constant_policy(0.5), NeutralAction(SPEC), mode="hysteresis", n=2, m=1,
                            on_switch=lambda td: seen.append(td["fallback_active"].item()), action_spec=SPEC)
    actions = []
    for t, flag in enumerate([False, True, True, False, True]):
        td = policy(TensorDict(observation=torch.ones(4), ood_flag=torch.tensor([flag]), is_init=torch.tensor([t == 0])))
        actions.append(td["action"].item())
        assert td["fallback_switched"].item() == (t in (2, 3))
    assert actions == [0.5, 0.5, 0.0, 0.5, 0.5]
    assert seen == [True, False]


def test_rollout_switches_one_step_after_the_flagged_transition():
    table = torch.zeros(1, 50)
    table[0, [3, 7, 8]] = 1.0
    env = monitored(table)
    policy = FallbackPolicy(constant_policy(0.1), NeutralAction(env.action_spec), mode="immediate", env=env)
    td = env.rollout(12, policy, break_when_any_done=False)
    assert td["next", "ood_flag"].flatten().nonzero().flatten().tolist() == [3, 7, 8]
    assert td["fallback_active"].flatten().nonzero().flatten().tolist() == [4, 8, 9]
    assert torch.equal(td["action"].flatten() == 0, td["fallback_active"].flatten())


def test_batched_sub_envs_switch_and_reset_independently_under_a_partial_reset():
    table = torch.zeros(2, 50)
    table[0, 2] = 1.0  # sub-env 0 flagged on transition 2 -> latched from step 3
    table[1, 4] = 1.0  # sub-env 1 flagged on transition 4 -> latched from step 5
    env = monitored(table, batch=2)
    policy = FallbackPolicy(constant_policy(0.0), NeutralAction(make_env("cartpole").action_spec), mode="latch",
                            env=env)
    td, active = env.reset(), []
    for t in range(9):
        td = policy(td)
        active.append(td["fallback_active"].flatten().tolist())
        td = step_mdp(env.step(td))
        if t == 5:  # restart sub-env 0 only
            td = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
    sub0, sub1 = [a[0] for a in active], [a[1] for a in active]
    assert sub0 == [False, False, False, True, True, True, False, False, False]
    assert sub1 == [False, False, False, False, False, True, True, True, True]


def test_rollout_with_auto_partial_resets_matches_the_reference_per_sub_env():
    table = (torch.rand(2, 60, generator=torch.Generator().manual_seed(0)) < 0.3).float()
    env = monitored(table, batch=2)
    policy = FallbackPolicy(constant_policy(2.0), NeutralAction(make_env("cartpole").action_spec),
                            mode="hysteresis", n=2, m=2, env=env)
    td = env.rollout(80, policy, break_when_any_done=False)
    inits = td["is_init"].squeeze(-1)
    assert (inits[1:, 0] != inits[1:, 1]).any(), "the sub-envs should restart at different steps"
    for i in range(2):
        got = td["fallback_active"][i].flatten().tolist()
        flags = td["ood_flag"][i].flatten().tolist()
        assert got == reference(flags, inits[i].tolist(), "hysteresis", 2, 2)


def test_works_in_a_collector():
    table = (torch.rand(2, 60, generator=torch.Generator().manual_seed(1)) < 0.2).float()
    env = monitored(table, batch=2)
    policy = FallbackPolicy(constant_policy(2.0), NeutralAction(make_env("cartpole").action_spec), mode="latch",
                            env=env)
    collector = Collector(env, policy, frames_per_batch=40, total_frames=80)
    batches = list(collector)
    collector.shutdown()
    data = torch.cat(batches, dim=-1)  # [2, T]
    assert data["fallback_active"].any()
    for i in range(2):
        got = data["fallback_active"][i].flatten().tolist()
        want = reference(data["ood_flag"][i].flatten().tolist(), data["is_init"][i].flatten().tolist(), "latch")
        assert got == want


def test_fail_safe_detector_error_hands_over_to_the_fallback():
    env = monitored(torch.zeros(1, 50), raise_at=4)
    policy = FallbackPolicy(constant_policy(0.1), NeutralAction(env.action_spec), mode="latch", env=env)
    with pytest.warns(UserWarning, match="fail-safe"):
        td = env.rollout(8, policy, break_when_any_done=False)
    assert td["fallback_active"].flatten().tolist() == [False] * 5 + [True] * 3
    assert td["action"].flatten()[5:].eq(0).all()
    errors = env.transform[0].errors
    assert errors and "detector broke" in errors[0]
    strict = TransformedEnv(make_env("cartpole"), OODTransform(ScriptedDetector(torch.zeros(1, 50), raise_at=2),
                                                               fail_safe=False), auto_unwrap=False)
    strict.append_transform(InitTracker())
    with pytest.raises(RuntimeError, match="detector broke"):
        strict.rollout(5, FallbackPolicy(constant_policy(), NeutralAction(SPEC), mode="latch", env=strict))


def test_mismatched_fallback_is_refused_at_construction():
    env = make_env("cartpole")
    with pytest.raises(ValueError, match="action shape"):
        FallbackPolicy(constant_policy(), NeutralAction(Bounded(-3.0, 3.0, shape=(2,))), env=env)
    with pytest.raises(ValueError, match="bounds"):
        FallbackPolicy(constant_policy(), NeutralAction(Bounded(-1.0, 1.0, shape=(1,))), action_spec=SPEC)
    wide = TensorDictModule(lambda o: torch.zeros(*o.shape[:-1], 2), in_keys=["observation"], out_keys=["action"])
    with pytest.raises(ValueError, match="fallback policy's action has shape"):
        FallbackPolicy(constant_policy(), wide, env=env)
    with pytest.raises(ValueError, match="outside"):
        FallbackPolicy(constant_policy(), constant_policy(5.0), env=env)
    with pytest.raises(TypeError, match="action_spec"):
        FallbackPolicy(constant_policy(), NeutralAction(SPEC))
    with pytest.raises(ValueError, match="mode"):
        FallbackPolicy(constant_policy(), NeutralAction(SPEC), mode="sometimes", action_spec=SPEC)


def test_missing_keys_give_clear_errors():
    latch = FallbackPolicy(constant_policy(), NeutralAction(SPEC), mode="latch", action_spec=SPEC)
    with pytest.raises(KeyError, match="InitTracker"):
        latch(TensorDict(observation=torch.ones(4), ood_flag=torch.tensor([True])))
    with pytest.raises(KeyError, match="OODTransform"):
        latch(TensorDict(observation=torch.ones(4), is_init=torch.tensor([True])))
    immediate = FallbackPolicy(constant_policy(), NeutralAction(SPEC), action_spec=SPEC)
    assert immediate(TensorDict(observation=torch.ones(4), ood_flag=torch.tensor([True])))["action"].item() == 0.0


def test_hold_last_action_holds_the_pre_switch_action_per_sub_env():
    policy = FallbackPolicy(TensorDictModule(lambda o: o[..., :1], in_keys=["observation"], out_keys=["action"]),
                            HoldLastAction(SPEC), mode="latch", action_spec=SPEC)
    obs = [[0.1, 0.2], [0.3, 0.4], [0.5, 0.6], [0.7, 0.8], [0.9, 1.0]]
    flags = [[False, False], [True, False], [False, True], [False, False], [False, False]]
    inits = [[True, True], [False, False], [False, False], [True, False], [False, False]]
    actions = []
    for o, f, i in zip(obs, flags, inits):
        td = TensorDict(observation=torch.tensor(o).unsqueeze(-1).expand(2, 4), ood_flag=torch.tensor(f).unsqueeze(-1),
                        is_init=torch.tensor(i).unsqueeze(-1), batch_size=[2])
        actions.append([round(a, 3) for a in policy(td)["action"].flatten().tolist()])
    # sub-env 0 holds 0.1 from step 1 until its restart at step 3; sub-env 1 holds 0.4 from step 2 on
    assert actions == [[0.1, 0.2], [0.1, 0.4], [0.1, 0.4], [0.7, 0.4], [0.9, 0.4]]


@pytest.mark.parametrize("task", ["cartpole", "dm-cheetah"])
def test_damping_opposes_joint_velocities_within_bounds(task):
    from torchrl_ood.transforms import mujoco_physics

    env = make_env(task, seed=0)
    td = env.rollout(5, break_when_any_done=False)[-1]
    brake = DampingFallback(env, gain=0.5)
    action = brake(step_mdp(td))["action"]
    model, data = mujoco_physics(env)
    qvel = torch.as_tensor(data.qvel, dtype=torch.float32)[brake.index]
    assert env.action_spec.is_in(action)
    moving = qvel.abs() > 1e-3
    assert moving.any() and (torch.sign(action[moving]) == -torch.sign(qvel[moving])).all()


def test_damping_from_the_observation_works_batched():
    env = SerialEnv(2, lambda: make_env("cartpole"))
    brake = DampingFallback(make_env("cartpole"), gain=1.0, velocity_index=[2])
    td = TensorDict(observation=torch.tensor([[0.0, 0.0, 0.5, 0.0], [0.0, 0.0, -10.0, 0.0]]), batch_size=[2])
    assert brake(td)["action"].flatten().tolist() == [-1.5, 3.0]
    with pytest.raises(TypeError, match="one MuJoCo env"):
        DampingFallback(env)
