"""Physics perturbations: onset bit-identity, nominal physics restored at reset, clear errors on bad input."""
import numpy as np
import pytest
import torch
from torchrl.envs import Compose, GymEnv, SerialEnv, StepCounter, TransformedEnv, check_env_specs

from torchrl_ood.envs import make_env
from torchrl_ood.transforms import (
    BodyMassFactor,
    ExternalForce,
    InjectionSchedule,
    PhysicsParameter,
    mujoco_physics,
)
from test_perturbations import fixed_actions, rollout, ReplayPolicy

torch.set_num_threads(1)

# model fields that a perturbation or mj_setConst may touch, plus the applied forces
CHECKED_MODEL = ("body_mass", "body_inertia", "body_subtreemass", "body_invweight0", "dof_invweight0", "dof_M0",
                 "actuator_acc0", "actuator_gear", "geom_friction")
CHECKED_DATA = ("xfrc_applied", "qfrc_applied")


def physics_snapshot(env):
    model, data = mujoco_physics(env)
    snap = {f: getattr(model, f).copy() for f in CHECKED_MODEL}
    snap.update({f: getattr(data, f).copy() for f in CHECKED_DATA})
    snap["opt.gravity"] = model.opt.gravity.copy()
    snap["opt.timestep"] = np.array(model.opt.timestep)
    return snap


def assert_same_physics(a, b):
    for key in a:
        assert np.array_equal(a[key], b[key]), key


PHYSICS_CASES = {
    "mass_all": ("halfcheetah", lambda s: BodyMassFactor(1.5, schedule=s)),
    "mass_named": ("halfcheetah", lambda s: BodyMassFactor(2.0, bodies=["torso", "ffoot"], schedule=s)),
    "force": ("halfcheetah", lambda s: ExternalForce("ffoot", (-15, 0, 0, 0, 0, 0), schedule=s)),
    "friction": ("halfcheetah", lambda s: PhysicsParameter("geom_friction", 0.1, index=(slice(None), 0),
                                                           operation="scale", schedule=s)),
    "gear": ("halfcheetah", lambda s: PhysicsParameter("actuator_gear", 2.0, index=(slice(None), 0),
                                                       operation="scale", schedule=s)),
    "gravity": ("halfcheetah", lambda s: PhysicsParameter("opt.gravity", -3.0, index=2, schedule=s)),
    "timestep": ("halfcheetah", lambda s: PhysicsParameter("opt.timestep", 0.02, schedule=s)),
    "dm_mass": ("dm-cheetah", lambda s: BodyMassFactor(1.5, schedule=s)),
    "dm_force": ("dm-cartpole", lambda s: ExternalForce("pole_1", (-10, 0, 0, 0, 0, 0), schedule=s)),
}


@pytest.mark.parametrize("name", PHYSICS_CASES)
def test_physics_onset_and_restore(name):
    task, make = PHYSICS_CASES[name]
    onset, n = 5, 20
    fresh = make_env(task)
    dim = fresh.action_spec.shape[-1]
    actions = fixed_actions(n, dim)
    ref = rollout(fresh, actions)
    nominal = physics_snapshot(fresh)

    env = TransformedEnv(make_env(task), make(InjectionSchedule(step=onset)), auto_unwrap=False)
    check_env_specs(env)
    out = rollout(env, actions)
    obs, obs_ref = out["next", "observation"], ref["next", "observation"]
    assert torch.equal(obs[:onset], obs_ref[:onset])
    if name == "friction":  # acts only through contacts: the feet touch the floor a few steps later
        assert (obs[onset:] != obs_ref[onset:]).any()
    else:
        assert (obs[onset] != obs_ref[onset]).any()
    assert out["next", "ood_label"][:, 0].tolist() == [False] * onset + [True] * (n - onset)

    # perturbed now; after reset the physics is nominal again, bit for bit
    perturbed = physics_snapshot(env)
    assert any(not np.array_equal(perturbed[k], nominal[k]) for k in nominal)
    env.set_seed(0)
    td = env.reset()
    assert_same_physics(physics_snapshot(env), nominal)
    # ... and a nominal episode in this simulator reproduces a fresh env's trajectory exactly
    again = env.base_env.rollout(n, ReplayPolicy(actions), auto_reset=False, tensordict=td)
    assert torch.equal(again["next", "observation"], obs_ref)


def test_mass_scales_inertia_and_keeps_state():
    """The mass change at the onset rescales inertia and derived constants and leaves the simulation state where
    the physics step put it.

    Mutation caught: ``_set_const_keep_state`` without its ``mj_getState`` / ``mj_setState`` bracket (so
    ``mj_setConst`` leaves the model at its rest pose ``qpos0``): the state after the onset step then differs from
    the observation that the env computed from the physics step, before the perturbation ran.
    """
    mass_factor = BodyMassFactor(1.5, bodies="torso", schedule=InjectionSchedule(step=3))
    env = TransformedEnv(make_env("halfcheetah"), mass_factor, auto_unwrap=False)
    model, data = mujoco_physics(env)
    mass, inertia, subtree = model.body_mass.copy(), model.body_inertia.copy(), model.body_subtreemass.copy()
    env.set_seed(0)
    td = env.reset()
    for _ in range(2):
        td = env.step(td.set("action", torch.ones(6)))["next"]
    assert model.body_mass[model.body("torso").id] == mass[model.body("torso").id]  # not yet applied
    td = env.step(td.set("action", torch.ones(6)))["next"]  # onset reached after this step: applied now
    torso = model.body("torso").id
    assert model.body_mass[torso] == mass[torso] * 1.5
    np.testing.assert_array_equal(model.body_inertia[torso], inertia[torso] * 1.5)
    assert model.body_subtreemass[0] > subtree[0]  # derived constants recomputed
    # HalfCheetah-v5's observation is (qpos[1:], qvel), computed by the env before the perturbation ran
    state = np.concatenate([data.qpos[1:], data.qvel]).astype(np.float32)
    assert not np.allclose(data.qpos, model.qpos0)  # the cheetah has moved away from its rest pose
    np.testing.assert_array_equal(state, td["observation"].numpy())  # mj_setConst did not move the state


def test_force_reapplied_every_step():
    env = TransformedEnv(make_env("halfcheetah"), ExternalForce("ffoot", (-15, 0, 0, 0, 0, 1)), auto_unwrap=False)
    model, data = mujoco_physics(env)
    foot = model.body("ffoot").id
    td = env.reset()
    for _ in range(3):
        data.xfrc_applied[:] = 0  # whoever clears it, the next perturbed transition has it back
        td = env.step(td.set("action", torch.zeros(6)))["next"]
        np.testing.assert_array_equal(data.xfrc_applied[foot], [-15, 0, 0, 0, 0, 1])


def test_locked_axis_force_is_a_no_op():
    """Why the suite's Reacher force is in-plane: Reacher-v5 cannot move along z, a z force does nothing."""
    actions = fixed_actions(50, 2)
    ref = rollout(make_env("reacher"), actions)["next", "observation"]
    z = rollout(TransformedEnv(make_env("reacher"), ExternalForce("body1", (0, 0, -5, 0, 0, 0)), auto_unwrap=False),
                actions)["next", "observation"]
    y = rollout(TransformedEnv(make_env("reacher"), ExternalForce("body1", (0, -5, 0, 0, 0, 0)), auto_unwrap=False),
                actions)["next", "observation"]
    assert (z - ref).abs().max() < 1e-5
    assert (y - ref).abs().max() > 0.1


def test_named_index():
    env = TransformedEnv(make_env("halfcheetah"), PhysicsParameter("geom_friction", 0.25, index=("floor", 0)),
                         auto_unwrap=False)
    model, _ = mujoco_physics(env)
    floor = model.geom("floor").id
    nominal = model.geom_friction.copy()
    env.rollout(2)
    expected = nominal.copy()
    expected[floor, 0] = 0.25
    np.testing.assert_array_equal(model.geom_friction, expected)


def test_physics_inside_compose_binds_at_reset():
    t = Compose(StepCounter(), BodyMassFactor(1.5))
    env = TransformedEnv(make_env("halfcheetah"), t, auto_unwrap=False)
    check_env_specs(env)
    assert env.rollout(3)["next", "ood_label"].all()


# ---- bad input -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: BodyMassFactor(0.0), "> 0"),
        (lambda: BodyMassFactor(-1.0), "> 0"),
        (lambda: ExternalForce("ffoot", (1, 0, 0)), "6 finite values"),
        (lambda: ExternalForce("ffoot", [float("nan")] * 6), "6 finite values"),
        (lambda: PhysicsParameter("geom_friction", 1.0, operation="multiply"), "operation"),
    ],
)
def test_bad_parameters_fail_at_construction(make, match):
    with pytest.raises(ValueError, match=match):
        make()


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: BodyMassFactor(1.5, bodies=["nose"]), "valid bodies: world, torso, bthigh"),
        (lambda: ExternalForce("nose", (1, 0, 0, 0, 0, 0)), "valid bodies: world, torso"),
        (lambda: PhysicsParameter("geom_fricton", 1.0), "did you mean geom_friction"),
        (lambda: PhysicsParameter("geom_friction", 1.0, index=("ice", 0)), "valid geoms: floor"),
        (lambda: PhysicsParameter("geom_friction", 1.0, index=(99, 0)), "do not fit"),
        (lambda: PhysicsParameter("opt.timestep", 0.1, index=0), "scalar"),
    ],
)
def test_bad_names_fail_when_appended(make, match):
    with pytest.raises(ValueError, match=match):
        TransformedEnv(make_env("halfcheetah"), make(), auto_unwrap=False)


def test_env_without_mujoco_is_a_clear_error():
    with pytest.raises(TypeError, match="no MuJoCo physics"):
        TransformedEnv(GymEnv("CartPole-v1"), BodyMassFactor(1.5))


def test_batched_env_is_a_clear_error():
    with pytest.raises(TypeError, match="inside each worker's env factory"):
        TransformedEnv(SerialEnv(2, lambda: make_env("cartpole")), ExternalForce("pole", (1, 0, 0, 0, 0, 0)))


def test_clone_binds_to_its_new_env():
    first = TransformedEnv(make_env("halfcheetah"), BodyMassFactor(2.0, schedule=InjectionSchedule(step=1)),
                           auto_unwrap=False)
    first.rollout(2)
    second = TransformedEnv(make_env("halfcheetah"), first.transform.clone(), auto_unwrap=False)
    nominal = mujoco_physics(make_env("halfcheetah"))[0].body_mass.copy()
    second.rollout(2)
    np.testing.assert_array_equal(mujoco_physics(second)[0].body_mass, nominal * 2.0)
    first.reset()  # the first env restores its own model only (and perturbs it again after one step)
    np.testing.assert_array_equal(mujoco_physics(first)[0].body_mass, nominal)
    np.testing.assert_array_equal(mujoco_physics(second)[0].body_mass, nominal * 2.0)
