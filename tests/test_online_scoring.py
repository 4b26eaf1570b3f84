"""The lean per-step path of OODTransform: equal to batched scoring, keys checked when attached, detector output
validated inside the rollout (fail-safe), failures visible from ParallelEnv workers."""
import copy
import functools
import math
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymEnv, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_ood import PEDM, OODDetector, OODTransform
from torchrl_ood.detectors.base import SCORE_TOLERANCE
from torchrl_ood.detectors.sequential import SequentialDetector

# float32 rounding: the single-step matmuls sum in another order than the batched ones
RTOL, ATOL = SCORE_TOLERANCE["rtol"], SCORE_TOLERANCE["atol"]


def make_env():
    return GymEnv("InvertedPendulum-v5")


def _steps(data: TensorDict, batch: tuple[int, ...]):
    """float32 s, a, s' of the first prod(batch) transitions of ``data``, shaped [*batch, dim], and those transitions."""
    flat = data.reshape(-1)[: math.prod(batch)]
    keys = ("observation", "action", ("next", "observation"))
    return [flat[k].float().reshape(*batch, flat[k].shape[-1]) for k in keys], flat


@pytest.mark.parametrize("options", [{}, {"aggregation": "mean"}, {"aggregation": "quantile", "quantile": 0.3},
                                     {"scoring": "pdf"}, {"scoring": "cdf"}, {"scoring": "variance"},
                                     {"probabilistic": False}])
def test_step_scorer_equals_batched_score(pendulum_data, options):
    """Catches: any difference between PEDM's lean single-step arithmetic and ``score`` (e.g. the input
    normalisation not folded into the flattened first layer, targets not standardised, the wrong score function)."""
    detector = PEDM.fit(pendulum_data, hidden=(16, 16), max_epochs=2, particles=30, progress=False, **options)
    for batch in [(), (5,), (2, 3)]:
        (obs, act, nxt), flat = _steps(pendulum_data, batch)
        scores, state = detector.step_scorer(torch.Size(batch))(obs, act, nxt, None)
        assert state is None and scores.shape == batch and scores.dtype == torch.float32
        torch.testing.assert_close(scores, detector.score(flat).reshape(batch), rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("options", [{}, {"aggregation": "mean"}, {"aggregation": "max"}, {"scoring": "variance"},
                                     {"probabilistic": False}])
def test_numpy_step_scorer_equals_batched_score(pendulum_data, options):
    """Catches: the optional numpy backend computing anything else than ``score`` (layers, bounds, target, the
    particle expansion or the aggregation)."""
    detector = PEDM.fit(pendulum_data, hidden=(16, 16), max_epochs=2, particles=30, progress=False, **options)
    for batch in [(), (5,), (2, 3)]:
        (obs, act, nxt), flat = _steps(pendulum_data, batch)
        scores, _ = detector.step_scorer(torch.Size(batch), backend="numpy")(obs, act, nxt, None)
        assert scores.shape == batch and scores.dtype == torch.float32
        torch.testing.assert_close(scores, detector.score(flat).reshape(batch), rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("options", [{}, {"scoring": "variance"}])
def test_numpy_step_scorer_scores_nonfinite_inputs_as_score_step(pendulum_data, options):
    """Catches: the numpy backend, which OODTransform trusts with non-finite inputs (``checks_inputs``), scoring a
    transition with NaN / inf in s, a or s' as anything but +inf, touching the other sub-envs' scores, or warning."""
    detector = PEDM.fit(pendulum_data, hidden=(16,), max_epochs=1, particles=30, progress=False, **options)
    step = detector.step_scorer(torch.Size([4]), backend="numpy")
    assert step.checks_inputs
    obs, act, nxt = (t.clone() for t in _steps(pendulum_data, (4,))[0])
    obs[1, 0], act[2, 0], nxt[3, 2] = math.nan, math.inf, -math.inf
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scores, _ = step(obs, act, nxt, None)
    expected, _ = detector.score_step(obs, act, nxt)
    assert (scores[1:] == math.inf).all() and math.isfinite(scores[0])
    torch.testing.assert_close(scores, expected, rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("below", [8.0, 150.0])
def test_numpy_step_scorer_far_below_the_variance_bound(pendulum_data, below):
    """Catches: the numpy backend's closed-form log-variance bound wrong where the raw log-variance falls far below
    its lower bound (mutation checked: the cap on e^-raw at 3 instead of 30 fails at 8 below), or overflowing there
    (a RuntimeWarning, an error here, at 150 below)."""
    detector = PEDM.fit(pendulum_data, hidden=(16,), max_epochs=1, particles=30, progress=False)
    dim = detector.observation_dim_
    with torch.no_grad():  # raw log-variance = min_logvar - below for every input
        detector.net.head.weight[..., dim:] = 0.0
        detector.net.head.bias[..., dim:] = detector.net.min_logvar - below
    (obs, act, nxt), flat = _steps(pendulum_data, (4,))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scores, _ = detector.step_scorer(torch.Size([4]), backend="numpy")(obs, act, nxt, None)
    torch.testing.assert_close(scores, detector.score(flat), rtol=RTOL, atol=ATOL)


def test_numpy_backend_online_equals_offline_and_refuses_what_it_lacks(fitted_pedm, pendulum_data):
    """Catches: OODTransform not passing ``step_backend`` on, or an unsupported backend failing inside a rollout
    instead of at construction."""
    env = TransformedEnv(make_env(), OODTransform(fitted_pedm, step_backend="numpy"))
    td = env.rollout(10, break_when_any_done=False)
    torch.testing.assert_close(td["next", "ood_score"].squeeze(-1), fitted_pedm.score(td), rtol=RTOL, atol=ATOL)
    cdf = PEDM.fit(pendulum_data, hidden=(8,), max_epochs=1, scoring="cdf", progress=False)
    with pytest.raises(ValueError, match="numpy step scorer needs"):
        OODTransform(cdf, threshold=1.0, step_backend="numpy")
    with pytest.raises(ValueError, match="unknown step-scorer backend"):
        OODTransform(fitted_pedm, step_backend="onnx")
    with pytest.raises(ValueError, match="only the 'torch' step scorer"):
        OODTransform(ScriptedDetector().fit(pendulum_data), threshold=1.0, step_backend="numpy")


def test_sequential_step_scorer_equals_score_step(fitted_pedm, pendulum_data):
    """Catches: SequentialDetector's lean path advancing its statistic differently from ``score_step``."""
    detector = SequentialDetector(fitted_pedm, statistic="cusum").fit(pendulum_data)
    episode = pendulum_data[0, :20]
    lean, state_lean, state = detector.step_scorer(torch.Size([])), None, None
    for t in range(20):
        s, a, n = (episode[t][k].float() for k in ("observation", "action", ("next", "observation")))
        expected, state = detector.score_step(s, a, n, state)
        got, state_lean = lean(s, a, n, state_lean)
        torch.testing.assert_close(got, expected, rtol=RTOL, atol=ATOL)


def test_online_rollout_equals_offline_on_a_batched_env(fitted_pedm):
    """Catches: the batched (addmm) first layer of the lean path laying out members and sub-envs wrongly."""
    env = TransformedEnv(SerialEnv(3, make_env), OODTransform(fitted_pedm))
    td = env.rollout(8, break_when_any_done=False)
    torch.testing.assert_close(td["next", "ood_score"].squeeze(-1), fitted_pedm.score(td), rtol=RTOL, atol=ATOL)
    assert not td["next", "ood_error"].any()


# ----------------------------------------------------------------------------- checks when attached
def test_missing_next_observation_key_fails_when_attached(pendulum_data):
    """Catches: the next-observation key not checked at attach time (it crashed at the first step before)."""
    data = pendulum_data.clone().set(("next", "obs2"), pendulum_data["next", "observation"])
    detector = PEDM.fit(data, hidden=(8,), max_epochs=1, progress=False, next_observation_key=("next", "obs2"))
    with pytest.raises(ValueError, match="no next-observation entry 'obs2'"):
        TransformedEnv(make_env(), OODTransform(detector, threshold=1.0))
    with pytest.raises(ValueError, match="no next-observation entry 'obs2'"):
        make_env().append_transform(OODTransform(detector, threshold=1.0))


def test_wrong_dims_fail_when_attached(fitted_pedm):
    """Catches: the next-observation or the action dim not compared with the fitted dims at attach time."""
    wrong_next = copy.deepcopy(fitted_pedm)
    wrong_next.next_observation_key = ("next", "step_count")  # a [1] entry, the detector was fitted on dim 4
    wrong_next.keys = type(wrong_next.keys)(next_observation=("next", "step_count"))
    with pytest.raises(ValueError, match="next-observation dim 4.*'step_count' has shape \\[1\\]"):
        TransformedEnv(make_env(), StepCounter()).append_transform(OODTransform(wrong_next))
    wrong_action = copy.deepcopy(fitted_pedm)
    wrong_action.action_dim_ = 2
    with pytest.raises(ValueError, match="action dim 2.*'action' has shape \\[1\\]"):
        TransformedEnv(make_env(), OODTransform(wrong_action))


# ----------------------------------------------------------------------------- output validation in a rollout
class ScriptedDetector(OODDetector):
    """Returns a scripted online output (``output``) to test OODTransform's validation of detector outputs."""

    def __init__(self, output: str = "ok", **keys):
        super().__init__(**keys)
        self.output = output

    def _fit(self, train, validation):
        pass

    def _score(self, data):
        return torch.zeros(len(data))

    def init_state(self, batch_shape):
        if self.output == "init_state raises":
            raise RuntimeError("no state today")
        return None

    def score_step(self, observation, action, next_observation, state=None):
        batch = observation.shape[:-1]
        outputs = {"ok": lambda: torch.full(batch, 0.25), "nan": lambda: torch.full(batch, math.nan),
                   "-inf": lambda: torch.full(batch, -math.inf), "float64": lambda: torch.full(batch, 0.25).double(),
                   "shape": lambda: torch.zeros(*batch, 2), "int": lambda: torch.zeros(batch, dtype=torch.long),
                   "init_state raises": lambda: torch.full(batch, 0.25)}
        return outputs[self.output](), state


def scripted_env(pendulum_data, output, fail_safe=True):
    detector = ScriptedDetector(output).fit(pendulum_data)
    return TransformedEnv(make_env(), OODTransform(detector, threshold=1.0, fail_safe=fail_safe))


@pytest.mark.parametrize("output", ["nan", "-inf", "shape", "int", "init_state raises"])
def test_invalid_detector_output_is_flagged_not_a_crash(pendulum_data, output):
    """Catches: removing the NaN/-inf check (NaN scores pass unflagged), the shape or dtype check (the entry
    has the wrong shape/dtype), or the init_state guard (the reset crashes) under ``fail_safe=True``."""
    env = scripted_env(pendulum_data, output)
    with pytest.warns(UserWarning, match="fail-safe"):
        td = env.rollout(4, break_when_any_done=False)
    assert td["next", "ood_score"].shape == (4, 1) and td["next", "ood_score"].dtype == torch.float32
    assert torch.isinf(td["next", "ood_score"]).all() and (td["next", "ood_score"] > 0).all()
    assert td["next", "ood_flag"].all() and td["next", "ood_error"].all()
    # every step counts; a failing init_state also counts once per reset (random actions may end an episode early)
    assert env.transform.error_count >= 4 + (output == "init_state raises")
    with pytest.raises((ValueError, TypeError, RuntimeError)):
        scripted_env(pendulum_data, output, fail_safe=False).rollout(2, break_when_any_done=False)


def test_float64_scores_are_valid_and_cast(pendulum_data):
    """Catches: a float64 score breaking the float32 spec (check_env_specs fails) or counted as a failure."""
    env = scripted_env(pendulum_data, "float64")
    check_env_specs(env)
    td = env.rollout(3, break_when_any_done=False)
    assert td["next", "ood_score"].dtype == torch.float32 and (td["next", "ood_score"] == 0.25).all()
    assert not td["next", "ood_error"].any() and env.transform.error_count == 0


def test_state_failure_clears_at_the_next_successful_reset(pendulum_data):
    """Catches: a failed init_state leaving the transform failing forever, or never failing at all."""
    env = scripted_env(pendulum_data, "init_state raises")
    with pytest.warns(UserWarning, match="no state today"):
        assert env.rollout(2, break_when_any_done=False)["next", "ood_error"].all()
    env.transform.detector.output = "ok"
    td = env.rollout(2, break_when_any_done=False)
    assert not td["next", "ood_error"].any() and (td["next", "ood_score"] == 0.25).all()


def _scripted_transformed_env(detector):
    return TransformedEnv(make_env(), OODTransform(detector, threshold=1.0))


def test_failures_inside_parallel_workers_are_visible_to_the_parent(pendulum_data):
    """Catches: the ``ood_error`` entry not written (the parent cannot see failures in its workers, whose
    transforms and error counts live in other processes)."""
    detector = ScriptedDetector("nan").fit(pendulum_data)
    env = ParallelEnv(2, functools.partial(_scripted_transformed_env, detector))
    try:
        td = env.rollout(3, break_when_any_done=False)
    finally:
        env.close()
    assert td["next", "ood_error"].shape == (2, 3, 1) and td["next", "ood_error"].all()
    assert td["next", "ood_flag"].all()
