"""ResidualDetector and fit_monitor: a fault that *lowers* the error magnitude, calibration on held-out nominal
episodes, attribution, online == offline in OODTransform (partial resets), persistence, bad inputs, NaN safety."""
import math
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import step_mdp

from torchrl_ood import PEDM, SCORE_TOLERANCE, NotFittedError, OODDetector, OODTransform, ResidualDetector, \
    SequentialDetector, fit_monitor
from torchrl_ood.checkpoint import CheckpointError
from torchrl_ood.metrics import auroc
from torchrl_ood.monitor import split_calibration

from test_sequential import pendulum

HORIZON, ONSET = 100, 20
A = torch.tensor([[0.95, 0.10], [-0.10, 0.95]])  # a damped rotation
B = torch.tensor([[0.0, 1.0]])


def linear_episodes(n: int, seed: int, gain: float = 1.0, offset: float = 0.0, onset: int = ONSET):
    """[n, HORIZON] episodes of s' = A s + gain * B (a + a * eps) with a noisy feedback policy; from ``onset`` on
    the actuator has ``gain`` and the second state gets ``offset`` per step.

    The actuator noise scales with the command, so a weaker actuator (gain 0.3) moves the state *less* than
    predicted and the prediction error *falls* (its variance drops from 0.64 to 0.7^2 + 0.3^2 0.64 = 0.55 units
    of a^2): per step, the fault shifts the residual along the action's effect by 0.7 / 0.8 of its spread.
    """
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, 2, generator=g)
    obs, act, nxt = [], [], []
    for t in range(HORIZON):
        a = -0.3 * s[:, 1:] + torch.randn(n, 1, generator=g)
        k = gain if t >= onset else 1.0
        push = a * (1.0 + 0.8 * torch.randn(n, 1, generator=g)) @ B * k
        s_next = s @ A.T + push + 0.02 * torch.randn(n, 2, generator=g)
        if t >= onset:
            s_next[:, 1] += offset
        obs.append(s), act.append(a), nxt.append(s_next)
        s = s_next
    stack = lambda xs: torch.stack(xs, 1)
    label = torch.zeros(n, HORIZON, 1, dtype=torch.bool)
    label[:, onset:] = gain != 1.0 or offset != 0.0
    return TensorDict({"observation": stack(obs), "action": stack(act),
                       "next": {"observation": stack(nxt), "ood_label": label}}, [n, HORIZON])


@pytest.fixture(scope="module")
def linear_pedm():
    return PEDM.fit(linear_episodes(20, seed=0), hidden=(32, 32), max_epochs=60, patience=10, particles=50,
                    progress=False)


@pytest.fixture(scope="module")
def linear_monitor(linear_pedm):
    """80 calibration episodes (40 set the threshold): the threshold from 20 episodes' maxima (their largest)
    varies between calibration sets by more than this weak fault's effect (split seeds 0 / 1 / 2 gave 7.5 / 3.1 /
    4.7 Gumbel units with 40 episodes, 4.3 / 3.9 / 3.9 with 80), and these tests are about the statistics."""
    return fit_monitor(None, linear_episodes(80, seed=1), base=linear_pedm)


def first_alarms(flags: torch.Tensor) -> torch.Tensor:
    """Index of each episode's first flag (HORIZON when none)."""
    hit = flags.long().cumsum(-1) == 0
    return hit.sum(-1)


# ----------------------------------------------------------------------------- the fault that calms the system
def test_weaker_actuator_lowers_the_magnitude_score_but_the_residual_monitor_flags_it(linear_pedm, linear_monitor):
    """Catches: a monitor built on the error magnitude alone (dropping the signed 'motion' / 'action' projections):
    the weaker actuator is then missed like PEDM's score misses it."""
    faulty = linear_episodes(30, seed=5, gain=0.3)
    label = faulty["next", "ood_label"].squeeze(-1)
    magnitude = auroc(linear_pedm.score(faulty).flatten(), label.flatten())
    assert magnitude < 0.6  # PEDM's score does not rise under the fault
    cusum = SequentialDetector(linear_pedm, statistic="cusum").fit(linear_episodes(20, seed=1))
    cusum.calibrate(linear_episodes(20, seed=2), target=0.05)
    assert first_alarms(cusum.predict(faulty)).lt(HORIZON).float().mean() < 0.5
    scores = linear_monitor.score(faulty)
    assert auroc(scores.flatten(), label.flatten()) > 0.9
    first = first_alarms(linear_monitor.predict(faulty))
    assert (first >= ONSET).float().mean() >= 0.9 and (first < HORIZON).float().mean() >= 0.9
    assert float((first - ONSET).float().median()) <= 40  # a weak per-step shift needs a few dozen steps


def test_magnitude_only_monitor_misses_the_weaker_actuator(linear_pedm):
    """The same fault through the per-step magnitude statistic alone: the signal is in the residual's direction."""
    std, thr = split_calibration(linear_episodes(80, seed=1), 0.05)
    only = ResidualDetector(linear_pedm, statistics=("step",)).fit(std).calibrate(thr, target=0.05)
    full = ResidualDetector(linear_pedm).fit(std).calibrate(thr, target=0.05)
    faulty = linear_episodes(30, seed=5, gain=0.3)
    detected = lambda d: float((first_alarms(d.predict(faulty)) < HORIZON).float().mean())
    assert detected(only) < detected(full) - 0.3


# ----------------------------------------------------------------------------- calibration
def test_held_out_false_alarm_rate_is_within_sampling_error_of_the_target(linear_pedm):
    """Twenty independent calibrations (40 nominal episodes each) and 60 held-out nominal episodes each: the
    achieved per-episode rate is 1/21 in expectation for a 5 % target (the conformal rank with 20 threshold
    episodes) and spreads by about 0.045 over calibrations, so the mean of twenty lies within 2.5 standard
    errors (0.025) of it. Catches: the threshold at rank ceil(n (1 - rate)) without the +1 (expected 2/21)."""
    rates = []
    for r in range(20):
        monitor = fit_monitor(None, linear_episodes(40, seed=100 + r), base=linear_pedm, seed=r)
        rates.append(monitor.false_alarm_rate(linear_episodes(60, seed=200 + r)))
    mean = sum(rates) / len(rates)
    assert 0.01 < mean <= 0.05 + 2.5 * 0.045 / math.sqrt(20), rates


def test_split_keeps_standardisation_and_threshold_episodes_apart():
    """Catches: a split that shares episodes between the parts, or gives the threshold fewer than 19."""
    data = linear_episodes(30, seed=3)
    std, thr = split_calibration(data, 0.05)
    a, b = std["collector", "traj_ids"].unique(), thr["collector", "traj_ids"].unique()
    assert (a.numel(), b.numel()) == (11, 19) and not torch.isin(a, b).any()
    assert std.numel() + thr.numel() == data.numel()


def test_standardising_on_one_episode_raises_a_clear_error(linear_pedm):
    """Catches: cross-fitting on a single episode (an empty half), which failed deep inside torch."""
    with pytest.raises(ValueError, match="at least 2 nominal episodes"):
        ResidualDetector(linear_pedm).fit(linear_episodes(1, seed=3))


def test_too_few_calibration_episodes_raise_a_clear_error(linear_pedm):
    with pytest.raises(ValueError, match="needs at least 24 nominal calibration episodes"):
        fit_monitor(None, linear_episodes(23, seed=1), base=linear_pedm)
    with pytest.raises(ValueError, match="needs at least 14"):
        fit_monitor(None, linear_episodes(12, seed=1), base=linear_pedm, false_alarm_rate=0.1)
    with pytest.raises(ValueError, match="false_alarm_rate"):
        fit_monitor(None, linear_episodes(40, seed=1), base=linear_pedm, false_alarm_rate=1.5)
    with pytest.raises(ValueError, match="nominal_train"):
        fit_monitor(None, linear_episodes(40, seed=1))


def test_fit_monitor_trains_its_own_pedm_and_records_the_split():
    monitor = fit_monitor(linear_episodes(6, seed=0), linear_episodes(30, seed=1), hidden=(16,), max_epochs=3,
                          particles=5)
    assert isinstance(monitor, ResidualDetector) and monitor.base.hidden == [16]
    assert (monitor.calibration_["episodes"], monitor.calibration_["standardisation_episodes"]) == (19, 11)


# ----------------------------------------------------------------------------- attribution
def test_attribution_points_at_the_dimension_an_offset_touches(linear_monitor):
    """An offset on state dimension 1 only: after the onset, that dimension carries most of the attribution.
    Catches: shares over the wrong slice of the statistics (e.g. the scalar features) or unnormalised shares."""
    faulty = linear_episodes(10, seed=6, offset=0.5)
    shares = linear_monitor.attribute(faulty)
    assert shares.shape == (10, HORIZON, 2)
    torch.testing.assert_close(shares.sum(-1), torch.ones(10, HORIZON))
    assert shares[:, ONSET + 5:, 1].mean() > 0.8


def test_attribution_online_in_transform_is_declared_and_equals_offline(fitted_pedm, pendulum_data):
    detector = ResidualDetector(fitted_pedm).fit(pendulum_data).calibrate(pendulum_data, target=0.2)
    env = TransformedEnv(SerialEnv(2, pendulum), OODTransform(detector))
    assert env.observation_spec["ood_attribution"].shape == (2, 4)
    env.set_seed(1)
    td = env.rollout(60, break_when_any_done=False)
    done = td["next", "done"].squeeze(-1)
    assert (done[0] != done[1]).any()  # a sub-env was reset while the other went on
    torch.testing.assert_close(td["next", "ood_score"].squeeze(-1), detector.score(td), **SCORE_TOLERANCE)
    torch.testing.assert_close(td["next", "ood_attribution"], detector.attribute(td), **SCORE_TOLERANCE)


def test_attribution_entry_only_for_detectors_that_support_it(fitted_pedm, pendulum_data):
    """Catches: declaring ood_attribution in the spec of a detector that cannot fill it."""
    plain = TransformedEnv(pendulum(), OODTransform(fitted_pedm))
    assert "ood_attribution" not in plain.observation_spec.keys()
    no_offset = ResidualDetector(fitted_pedm, statistics=("motion", "action")).fit(pendulum_data)
    no_offset.calibrate(pendulum_data, target=0.2)
    env = TransformedEnv(pendulum(), OODTransform(no_offset))
    assert "ood_attribution" not in env.observation_spec.keys() and not no_offset.supports_attribution
    assert "ood_attribution" not in env.rollout(3)["next"].keys()


# ----------------------------------------------------------------------------- persistence
def test_save_load_round_trip(linear_monitor, tmp_path):
    linear_monitor.save(tmp_path / "monitor.safetensors")
    loaded = OODDetector.load(tmp_path / "monitor.safetensors")
    assert isinstance(loaded, ResidualDetector) and loaded.get_params() == linear_monitor.get_params()
    assert (loaded.threshold_, loaded.calibration_) == (linear_monitor.threshold_, linear_monitor.calibration_)
    data = linear_episodes(3, seed=9, gain=0.3)
    assert torch.equal(loaded.score(data), linear_monitor.score(data))
    assert torch.equal(loaded.attribute(data), linear_monitor.attribute(data))
    with pytest.raises(CheckpointError):
        PEDM.load(tmp_path / "monitor.safetensors")


# ----------------------------------------------------------------------------- bad inputs and safety
def test_bad_arguments_are_refused(fitted_pedm, linear_pedm):
    with pytest.raises(TypeError, match="PEDM"):
        ResidualDetector(SequentialDetector(fitted_pedm))
    with pytest.raises(ValueError, match="smoothing"):
        ResidualDetector(fitted_pedm, smoothing=(1.0,))
    with pytest.raises(ValueError, match="statistics"):
        ResidualDetector(fitted_pedm, statistics=("speed",))
    with pytest.raises(ValueError, match="smoothing weight"):
        ResidualDetector(fitted_pedm, statistics=("mewma",), smoothing=())
    with pytest.raises(NotFittedError, match="base"):
        ResidualDetector(PEDM()).fit(linear_episodes(2, seed=0))
    with pytest.raises(ValueError, match="observation / action dims"):
        ResidualDetector(linear_pedm).fit(TensorDict({"observation": torch.zeros(2, 5, 3), "action": torch.zeros(
            2, 5, 1), "next": {"observation": torch.zeros(2, 5, 3)}}, [2, 5]))
    with pytest.raises(NotFittedError):
        ResidualDetector(linear_pedm).score(linear_episodes(1, seed=0))


def test_step_statistic_alone_needs_no_smoothing(fitted_pedm, pendulum_data):
    """``statistics=("step",), smoothing=()`` is accepted, so it fits and scores online as offline. Catches: the
    MEWMA precisions stacked from an empty list (fit failed inside torch.stack; seen)."""
    detector = ResidualDetector(fitted_pedm, statistics=("step",), smoothing=()).fit(pendulum_data).calibrate(
        pendulum_data, target=0.2)
    assert detector.statistic_names == ["step"]
    env = TransformedEnv(pendulum(), OODTransform(detector))
    env.set_seed(2)
    td = env.rollout(40, break_when_any_done=False)
    torch.testing.assert_close(td["next", "ood_score"].squeeze(-1), detector.score(td), **SCORE_TOLERANCE)


def test_nan_step_scores_inf_latches_and_online_equals_offline(linear_monitor):
    """Catches: a NaN state (0 * inf in the alpha = 1 EWMA) or a non-finite input scored as finite."""
    data = linear_episodes(2, seed=8)
    data["next", "observation"][0, 10] = math.nan
    offline = linear_monitor.score(data)
    assert not torch.isnan(offline).any() and (offline[0, 10:] == math.inf).all()
    assert torch.isfinite(offline[0, :10]).all() and torch.isfinite(offline[1]).all()
    shares = linear_monitor.attribute(data)
    assert torch.isfinite(shares).all() and torch.allclose(shares[0, 12], torch.full((2,), 0.5))
    state, online = linear_monitor.init_state(torch.Size([2])), []
    for t in range(HORIZON):
        step = data[:, t]
        score, state = linear_monitor.score_step(step["observation"], step["action"], step["next", "observation"],
                                                 state)
        online.append(score)
    torch.testing.assert_close(torch.stack(online, 1), offline, **SCORE_TOLERANCE)
    state = linear_monitor.reset_state(state, torch.tensor([True, False]))
    assert (state[0] == 0).all() and torch.isfinite(state[1]).all()


@pytest.mark.parametrize("bad", [math.nan, math.inf, 1e12])
@pytest.mark.parametrize("entry", ["observation", "action", ("next", "observation")])
def test_numpy_scorer_takes_any_input_as_score_step_does(linear_monitor, entry, bad):
    """Catches: the numpy step scorer, which OODTransform trusts with non-finite inputs (``checks_inputs``),
    scoring NaN / inf as finite, not latching the sub-env, warning, or differing from score_step (1e12: finite,
    past MAX_INPUT_Z for s and a)."""
    data = linear_episodes(3, seed=9)
    data[entry][1, 5] = bad
    step, state, expected_state = linear_monitor.step_scorer(torch.Size([3]), backend="numpy"), None, None
    assert step.checks_inputs
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for t in range(12):
            s, a, s_next = data[:, t]["observation"], data[:, t]["action"], data[:, t]["next", "observation"]
            score, state = step(s, a, s_next, state)
            expected, expected_state = linear_monitor.score_step(s, a, s_next, expected_state)
            torch.testing.assert_close(score, expected, **SCORE_TOLERANCE)
    assert torch.isfinite(score[[0, 2]]).all()
    assert score[1] == math.inf or (entry == ("next", "observation") and bad == 1e12)


def test_transform_leaves_nonfinite_inputs_to_a_scorer_that_checks_them(fitted_pedm, pendulum_data, monkeypatch):
    """Catches: the safe outcome lost where OODTransform no longer checks the inputs (the numpy scorer's
    ``checks_inputs``): a NaN observation scores +inf and stays flagged, with no detector error, and the
    checked ``score_step`` is not needed for it."""
    detector = ResidualDetector(fitted_pedm).fit(pendulum_data).calibrate(pendulum_data, target=0.2)
    monkeypatch.setattr(detector, "score_step", lambda *args: pytest.fail("the checked path was taken"))
    env = TransformedEnv(pendulum(), OODTransform(detector))
    td = env.rand_action(env.reset())
    td["observation"] = torch.full_like(td["observation"], math.nan)
    for _ in range(2):
        td = env.step(td)
        assert td["next", "ood_score"].item() == math.inf and td["next", "ood_flag"].item()
        assert not td["next", "ood_error"].item()
        td = env.rand_action(step_mdp(td))
