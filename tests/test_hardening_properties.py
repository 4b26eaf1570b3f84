"""Property-based hardening tests (issue 10): random shapes, dtypes, NaN/Inf, empty batches and missing keys at the
public entry points, each ending in the documented outcome: a clear error before the rollout, or the safe flag
(+inf score) inside it.

Every ``@given`` is bounded (``max_examples``, no deadline) so the file runs in well under a minute on one thread.
"""
import math

import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import Bounded

from conftest import pendulum_rollouts
from torchrl_ood import BASELINES, PEDM, CheckpointError, FallbackPolicy, NeutralAction, OODDetector, OODTransform, \
    SequentialDetector
from torchrl_ood.transforms import ActionFactor, ActionNoise, ActionOffset, BodyMassFactor, ExternalForce, \
    InjectionSchedule, PhysicsParameter, SensorCalibration, SensorDrift, SensorNoise, SensorShutdown

OBS, ACT = 4, 1  # InvertedPendulum-v5
FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
TINY = {
    "GAUSSIAN": {},
    "GMM": dict(n_components=2, n_init=1),
    "IFOREST": dict(n_estimators=10),
    "KNN": {},
    "KNN+": {},
    "LSTM": dict(num_layers=1, hidden_size=8, max_epochs=2),
    "LSTM+": dict(num_layers=1, hidden_size=8, max_epochs=2),
    "RIQN": dict(hidden_size=8, n_cos=8, max_epochs=2),
}


@pytest.fixture(scope="module")
def detectors(fitted_pedm, pendulum_data):
    """PEDM, every baseline (tiny) and a CUSUM over PEDM, all fitted and calibrated."""
    held_out = pendulum_rollouts(2, seed=1)
    out = {"PEDM": fitted_pedm}
    for name, kwargs in TINY.items():
        out[name] = BASELINES[name](**kwargs).fit(pendulum_data).calibrate(held_out, rule="max")
    out["CUSUM"] = SequentialDetector(fitted_pedm, "cusum").fit(pendulum_data).calibrate(held_out, rule="max")
    return out


NAMES = ["PEDM", *TINY, "CUSUM"]
MEMORYLESS = ["PEDM", "GAUSSIAN", "GMM", "IFOREST", "KNN", "KNN+"]

# ------------------------------------------------------------------------------------------------------ strategies
batch_shapes = st.lists(st.integers(0, 4), min_size=1, max_size=3).map(tuple)
dtypes = st.sampled_from([torch.float32, torch.float64, torch.int32, torch.int64])
specials = st.sampled_from([float("nan"), float("inf"), -float("inf")])


@st.composite
def transitions(draw, shape=None, allow_nonfinite=True):
    """A TensorDict of (s, a, s') with a random batch shape and dtype; NaN/Inf sprinkled into float inputs.

    Returns (td, nonfinite) where ``nonfinite`` [*batch] marks transitions with a non-finite s, a or s'.
    """
    shape = draw(batch_shapes) if shape is None else shape
    dtype = draw(dtypes)
    seed = draw(st.integers(0, 2**31 - 1))
    gen = torch.Generator().manual_seed(seed)
    values = {k: torch.randn(*shape, d, generator=gen) * 2 for k, d in (("o", OBS), ("a", ACT), ("n", OBS))}
    nonfinite = torch.zeros(shape, dtype=torch.bool)
    if dtype.is_floating_point and allow_nonfinite and math.prod(shape) > 0:
        for k in values:
            hit = torch.rand(values[k].shape, generator=gen) < draw(st.sampled_from([0.0, 0.05, 0.3]))
            values[k] = torch.where(hit, draw(specials), values[k])
            nonfinite |= hit.any(-1)
    values = {k: (v.round() if not dtype.is_floating_point else v).to(dtype) for k, v in values.items()}
    td = TensorDict({"observation": values["o"], "action": values["a"], "next": {"observation": values["n"]}},
                    batch_size=shape)
    return td, nonfinite


def _td(shape, dim=OBS):
    """Plain finite transitions of batch ``shape`` (for the tests that vary something else)."""
    return TensorDict({"observation": torch.randn(*shape, dim), "action": torch.randn(*shape, ACT),
                       "next": {"observation": torch.randn(*shape, dim)}}, batch_size=shape)


# ------------------------------------------------------------------------------------------------------ detector score
@pytest.mark.parametrize("name", NAMES)
@FAST
@given(data=transitions())
def test_score_shape_dtype_and_nonfinite(detectors, name, data):
    """score(): shape = batch shape, float32, never NaN, +inf exactly on non-finite transitions (memoryless)."""
    td, nonfinite = data
    scores = detectors[name].score(td)
    assert scores.shape == td.batch_size and scores.dtype == torch.float32
    assert not torch.isnan(scores).any()
    assert torch.isposinf(scores[nonfinite]).all()
    if name in MEMORYLESS:
        assert torch.isfinite(scores[~nonfinite]).all()


@pytest.mark.parametrize("name", NAMES)
def test_score_empty_batch(detectors, name):
    """An empty batch scores to an empty tensor (no error from the underlying model)."""
    for shape in ((0,), (3, 0), (0, 5)):
        td = _td(shape)
        assert detectors[name].score(td).shape == torch.Size(shape)


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=10, deadline=None)
@given(missing=st.sampled_from(["observation", "action", ("next", "observation")]), shape=batch_shapes)
def test_missing_key_is_a_clear_keyerror(detectors, name, missing, shape):
    td = _td(shape)
    with pytest.raises(KeyError, match="lack the .* key"):
        detectors[name].score(td.exclude(missing))


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=10, deadline=None)
@given(obs_dim=st.integers(1, 8), act_dim=st.integers(1, 3))
def test_wrong_dims_are_a_clear_valueerror(detectors, name, obs_dim, act_dim):
    assume((obs_dim, act_dim) != (OBS, ACT))
    td = TensorDict({"observation": torch.zeros(3, obs_dim), "action": torch.zeros(3, act_dim),
                     "next": {"observation": torch.zeros(3, obs_dim)}}, [3])
    with pytest.raises(ValueError, match="fitted on observation dim"):
        detectors[name].score(td)


def test_not_a_tensordict_is_a_typeerror(detectors):
    with pytest.raises(TypeError, match="expected a TensorDict"):
        detectors["PEDM"].score({"observation": torch.zeros(2, OBS)})


# ------------------------------------------------------------------------------------------------------ detector fit
@settings(max_examples=12, deadline=None)
@given(data=transitions(shape=(2, 12)))
def test_fit_accepts_clean_data_of_any_dtype_and_refuses_nonfinite(data):
    td, nonfinite = data
    kwargs = dict(hidden=(8,), max_epochs=1, particles=4, progress=False)
    if nonfinite.any():
        with pytest.raises(ValueError, match="contain NaN/Inf"):
            PEDM.fit(td, **kwargs)
    else:
        detector = PEDM.fit(td, **kwargs)
        assert detector.observation_dim_ == OBS and detector.action_dim_ == ACT


@pytest.mark.parametrize("name", ["PEDM", *TINY])
def test_fit_refuses_empty_and_missing_keys(name, pendulum_data):
    build = (lambda: PEDM(hidden=(8,), max_epochs=1, particles=4, progress=False)) if name == "PEDM" \
        else (lambda: BASELINES[name](**TINY[name]))
    with pytest.raises(ValueError, match="empty"):
        build().fit(pendulum_data[:, :0])
    with pytest.raises(KeyError, match="action"):
        build().fit(pendulum_data.exclude("action"))
    assert not build().is_fitted


# ------------------------------------------------------------------------------------------------------ OODTransform
def _one_step(transform, obs, action, next_obs):
    batch = obs.shape[:-1]
    transform._reset(None, TensorDict({"observation": obs.clone()}, batch))
    root = TensorDict({"observation": obs, "action": action}, batch)
    return transform._step(root, TensorDict({"observation": next_obs}, batch))


@pytest.mark.parametrize("name", NAMES)
@FAST
@given(data=transitions(shape=(6,)))
def test_transform_step_flags_exactly_the_nonfinite_steps(detectors, name, data):
    """Inside a rollout, with a threshold no finite score reaches, the flag is True exactly on NaN/Inf inputs."""
    td, nonfinite = data
    transform = OODTransform(detectors[name], threshold=1e30)
    out = _one_step(transform, td["observation"].float(), td["action"].float(), td["next", "observation"].float())
    assert out["ood_flag"].shape == (6, 1) and out["ood_flag"].dtype == torch.bool
    assert out["ood_score"].dtype == torch.float32
    assert torch.equal(out["ood_flag"].squeeze(-1), nonfinite)


@pytest.mark.parametrize("name", ["PEDM", "LSTM", "CUSUM"])
@settings(max_examples=8, deadline=None)
@given(pattern=st.lists(st.lists(st.booleans(), min_size=3, max_size=3), min_size=2, max_size=8))
def test_transform_flags_nonfinite_steps_over_an_episode(detectors, name, pattern):
    """Over several steps of a batched env: every NaN step is flagged; memoryless detectors flag nothing else."""
    transform = OODTransform(detectors[name], threshold=1e30)
    obs = torch.zeros(3, OBS)
    transform._reset(None, TensorDict({"observation": obs}, [3]))
    for row in pattern:
        bad = torch.tensor(row)
        next_obs = torch.where(bad.unsqueeze(-1), float("nan"), torch.randn(3, OBS) * 0.1)
        root = TensorDict({"observation": obs, "action": torch.zeros(3, ACT)}, [3])
        flag = transform._step(root, TensorDict({"observation": next_obs}, [3]))["ood_flag"].squeeze(-1)
        assert flag[bad].all()
        if name in MEMORYLESS:
            assert not flag[~bad].any()
        obs = torch.nan_to_num(next_obs)


class _Broken(OODDetector):
    """A fitted detector whose scoring always raises (to exercise fail_safe)."""

    def _fit(self, train, validation):
        pass

    def _score(self, data):
        raise RuntimeError("model exploded")


@settings(max_examples=10, deadline=None)
@given(batch=st.integers(1, 5))
def test_transform_fail_safe_flags_every_step_and_records_the_error(pendulum_data, batch):
    detector = _Broken().fit(pendulum_data)
    safe = OODTransform(detector, threshold=0.0)
    with pytest.warns(UserWarning, match="fail-safe"):
        out = _one_step(safe, torch.zeros(batch, OBS), torch.zeros(batch, ACT), torch.zeros(batch, OBS))
    assert out["ood_flag"].all() and torch.isposinf(out["ood_score"]).all()
    assert safe.errors and "model exploded" in safe.errors[0]
    with pytest.raises(RuntimeError, match="model exploded"):
        _one_step(OODTransform(detector, threshold=0.0, fail_safe=False), torch.zeros(batch, OBS),
                  torch.zeros(batch, ACT), torch.zeros(batch, OBS))


def test_transform_construction_errors(pendulum_data, fitted_pedm):
    with pytest.raises(TypeError, match="must be an OODDetector"):
        OODTransform(object())
    with pytest.raises(RuntimeError, match="fitted"):
        OODTransform(PEDM())
    uncalibrated = PEDM.fit(pendulum_data, hidden=(8,), max_epochs=1, particles=4, progress=False)
    with pytest.raises(RuntimeError, match="threshold"):
        OODTransform(uncalibrated)


@pytest.mark.parametrize("threshold", [float("nan"), float("inf"), -float("inf")])
def test_regression_nonfinite_threshold_is_refused(fitted_pedm, threshold):
    """Found here: OODTransform(detector, threshold=nan) (or +inf) never flagged anything, NaN inputs included."""
    with pytest.raises(ValueError, match="threshold must be finite"):
        OODTransform(fitted_pedm, threshold=threshold)


# ------------------------------------------------------------------------------------------------------ perturbations
any_float = st.floats(allow_nan=True, allow_infinity=True, width=32)


def _check(build, valid: bool):
    """``build()`` succeeds exactly when the parameters are valid, else raises ValueError at construction."""
    if valid:
        build()
    else:
        with pytest.raises(ValueError):
            build()


@settings(max_examples=60, deadline=None)
@given(x=any_float, y=any_float)
def test_action_perturbation_parameters(x, y):
    finite = math.isfinite(x)
    _check(lambda: ActionOffset(x), finite)
    _check(lambda: ActionOffset([0.0, x]), finite)
    _check(lambda: ActionFactor(x), finite)
    _check(lambda: ActionNoise(x, mean=y), finite and x >= 0 and math.isfinite(y))


@settings(max_examples=60, deadline=None)
@given(x=any_float, y=any_float, fraction=any_float)
def test_sensor_perturbation_parameters(x, y, fraction):
    _check(lambda: SensorNoise(mean=y, std=x), math.isfinite(x) and x >= 0 and math.isfinite(y))
    _check(lambda: SensorCalibration(x), math.isfinite(x))
    _check(lambda: SensorDrift(x), math.isfinite(x) and x > 0)
    _check(lambda: SensorShutdown(fraction=fraction), 0 < fraction <= 1)


@settings(max_examples=60, deadline=None)
@given(x=any_float, force=st.lists(any_float, min_size=0, max_size=7))
def test_physics_perturbation_parameters(x, force):
    _check(lambda: BodyMassFactor(x), math.isfinite(x) and x > 0)
    _check(lambda: ExternalForce("pole", force), len(force) == 6 and all(map(math.isfinite, force)))
    _check(lambda: PhysicsParameter("opt.gravity", x, operation="scale"), math.isfinite(x))


@settings(max_examples=60, deadline=None)
@given(step=st.one_of(st.none(), st.integers(-5, 5)), low=st.integers(-3, 5), horizon=st.one_of(st.none(),
       st.integers(-3, 8)), magnitude=any_float, seed=st.one_of(st.none(), st.integers(-3, 3)))
def test_injection_schedule_parameters(step, low, horizon, magnitude, seed):
    valid = ((step is None) != (horizon is None) and (step is None or step >= 0)
             and (horizon is None or 0 <= low < horizon) and math.isfinite(magnitude) and magnitude >= 0
             and (seed is None or seed >= 0))
    _check(lambda: InjectionSchedule(step, low=low, horizon=horizon, magnitude=magnitude, seed=seed), valid)


# ------------------------------------------------------------------------------------------------------ FallbackPolicy
def _reference_switching(mode, n, m, flags, inits):
    """The documented rule, one sub-env at a time: the expected ``fallback_active`` per step."""
    active, run, out = False, 0, []
    for flag, init in zip(flags, inits):
        if init:
            active, run = False, 0
        if mode == "immediate":
            active = flag
        elif mode == "latch":  # on the n-th consecutive flag (issue 18)
            run = run + 1 if flag and not active else 0
            active = active or run >= n
        else:
            toward = (not flag) if active else flag
            run = run + 1 if toward else 0
            if run >= (m if active else n):
                active, run = not active, 0
        out.append(active)
    return out


@settings(max_examples=40, deadline=None)
@given(mode=st.sampled_from(["immediate", "latch", "hysteresis"]), n=st.integers(1, 4), m=st.integers(1, 4),
       batch=st.integers(1, 3), steps=st.integers(1, 30), seed=st.integers(0, 2**31 - 1))
def test_fallback_follows_the_documented_switching_rule(mode, n, m, batch, steps, seed):
    from tensordict.nn import TensorDictModule

    gen = torch.Generator().manual_seed(seed)
    flags = torch.rand(steps, batch, generator=gen) < 0.4
    inits = torch.rand(steps, batch, generator=gen) < 0.1
    inits[0] = True
    spec = Bounded(-2.0, 2.0, shape=(ACT,))
    primary = TensorDictModule(lambda o: torch.ones(*o.shape[:-1], ACT), in_keys=["observation"], out_keys=["action"])
    switches = []
    policy = FallbackPolicy(primary, NeutralAction(spec), mode=mode, n=n, m=m, action_spec=spec,
                            on_switch=lambda td: switches.append(td["fallback_switched"].clone()))
    got, switched = [], []
    for t in range(steps):
        td = policy(TensorDict(observation=torch.zeros(batch, OBS), ood_flag=flags[t].unsqueeze(-1),
                               is_init=inits[t].unsqueeze(-1), batch_size=[batch]))
        active = td["fallback_active"].squeeze(-1)
        assert torch.equal(td["action"].squeeze(-1), torch.where(active, 0.0, 1.0))
        got.append(active)
        switched.append(td["fallback_switched"].squeeze(-1))
    got, switched = torch.stack(got), torch.stack(switched)
    for b in range(batch):
        expected = _reference_switching(mode, n, m, flags[:, b].tolist(), inits[:, b].tolist())
        assert got[:, b].tolist() == expected
    previous = torch.cat([torch.zeros(1, batch, dtype=torch.bool), got[:-1]])
    previous[inits] = False
    assert torch.equal(switched, got != previous)
    assert len(switches) == int(switched.any(-1).sum())


@settings(max_examples=10, deadline=None)
@given(mode=st.sampled_from(["immediate", "latch", "hysteresis"]), n=st.integers(-2, 2), m=st.integers(-2, 2))
def test_fallback_construction_errors(mode, n, m):
    spec = Bounded(-1.0, 1.0, shape=(ACT,))
    _check(lambda: FallbackPolicy(NeutralAction(spec), NeutralAction(spec), mode=mode, n=n, m=m, action_spec=spec),
           n >= 1 and m >= 1)
    with pytest.raises(ValueError, match="mode"):
        FallbackPolicy(NeutralAction(spec), NeutralAction(spec), mode="sometimes", action_spec=spec)
    with pytest.raises(ValueError, match="action spec differs"):
        FallbackPolicy(NeutralAction(spec), NeutralAction(Bounded(-1.0, 1.0, shape=(2,))), action_spec=spec)


def test_fallback_without_flag_or_init_is_a_clear_keyerror():
    spec = Bounded(-1.0, 1.0, shape=(ACT,))
    policy = FallbackPolicy(NeutralAction(spec), NeutralAction(spec), mode="latch", action_spec=spec)
    with pytest.raises(KeyError, match="ood_flag"):
        policy(TensorDict(is_init=torch.ones(1, dtype=torch.bool)))
    with pytest.raises(KeyError, match="InitTracker"):
        policy(TensorDict(ood_flag=torch.ones(1, dtype=torch.bool)))


# ------------------------------------------------------------------------------------------------------ save / load
@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=transitions(shape=(2, 7)))
def test_save_load_round_trip(detectors, name, data, tmp_path):
    """A reloaded detector has the same class, threshold and (bitwise) scores, NaN rows included."""
    td, _ = data
    path = tmp_path / f"{name}.safetensors"
    detectors[name].save(path)
    loaded = OODDetector.load(path)
    assert type(loaded) is type(detectors[name]) and loaded.threshold_ == detectors[name].threshold_
    assert torch.equal(loaded.score(td), detectors[name].score(td))
    with pytest.raises(CheckpointError, match="not a"):
        (PEDM if name != "PEDM" else SequentialDetector).load(path)


@pytest.mark.parametrize("build", [
    lambda: ActionOffset(float("nan")), lambda: ActionOffset([0.0, float("inf")]), lambda: ActionFactor(float("inf")),
    lambda: ActionNoise(float("nan")), lambda: ActionNoise(0.1, mean=float("inf")),
    lambda: SensorNoise(mean=float("nan")), lambda: SensorNoise(mean=float("-inf"), std=0.1),
])
def test_regression_nonfinite_perturbation_parameters_are_refused(build):
    """Found by the properties above: these were accepted and sent NaN/Inf actions or observations."""
    with pytest.raises(ValueError, match="finite"):
        build()


def test_transform_on_an_incompatible_env_fails_before_the_rollout(fitted_pedm):
    """A detector fitted on InvertedPendulum (4 / 1 dims) on HalfCheetah (17 / 6): a ValueError naming the dims when
    the env is built, not a crash mid-rollout."""
    from torchrl_ood.envs import make_env

    with pytest.raises(ValueError, match="observation dim 4.*shape \\[17\\]"):
        make_env("halfcheetah").append_transform(OODTransform(fitted_pedm)).reset()


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**62), low=st.integers(0, 50), span=st.integers(1, 500), index=st.integers(0, 64),
       episode=st.integers(0, 10_000))
def test_injection_onsets_stay_in_range_and_replay(seed, low, span, index, episode):
    schedule = InjectionSchedule(low=low, horizon=low + span, seed=seed)
    onset = schedule.onsets(torch.tensor([index]), torch.tensor([episode]))
    assert onset.dtype == torch.int64 and low <= int(onset) < low + span
    assert torch.equal(onset, InjectionSchedule(low=low, horizon=low + span, seed=seed).onsets(
        torch.tensor([index]), torch.tensor([episode])))
