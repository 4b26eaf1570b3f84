"""Confidence mode of the per-episode calibration (alarm issue, item 2): the rank rule against the Beta closed form,
the error naming the episodes a (target, confidence) pair needs, the guarantee over repeated calibrations on
synthetic episode maxima of a known distribution, and ``fit_monitor(..., confidence=)`` end to end with a save/load."""
import math

import numpy as np
import pytest
import torch
from scipy.stats import beta
from tensordict import TensorDict

from torchrl_ood import PEDM, OODDetector, fit_monitor
from torchrl_ood.detectors.episode_calibration import EpisodeCalibration, confident_rank, required_episodes

from test_residual import HORIZON, linear_episodes

TARGET, CONFIDENCE = 0.05, 0.9
STEPS = 5  # steps per synthetic episode: i.i.d. Uniform(0, 1) scores, so an episode maximum has CDF u^STEPS


class UniformSteps(EpisodeCalibration, OODDetector):
    """Stub whose per-step score is s'[0]: the episode maxima are whatever the test draws."""

    def _fit(self, train, validation):
        pass

    def _score(self, data):
        return data.next_observation[:, 0]


def uniform_episodes(scores: torch.Tensor) -> TensorDict:
    """[n, STEPS] transitions whose scores are ``scores`` ([n, STEPS])."""
    zeros = torch.zeros(*scores.shape, 1)
    return TensorDict({"observation": zeros, "action": zeros, "next": {"observation": scores.unsqueeze(-1)}},
                      list(scores.shape))


@pytest.fixture(scope="module")
def stub():
    return UniformSteps.fit(uniform_episodes(torch.rand(2, STEPS)))


def exceed_probability(n: int, k: int, target: float) -> float:
    """P(the alarm probability of the threshold at rank k of n maxima > target): its Beta(n + 1 - k, k) tail."""
    return float(beta.sf(target, n + 1 - k, k))


# ----------------------------------------------------------------------------- the rank rule
@pytest.mark.parametrize("n, target, confidence", [
    (45, 0.05, 0.9), (46, 0.05, 0.9), (80, 0.05, 0.9), (100, 0.05, 0.9), (1000, 0.05, 0.9), (20, 0.2, 0.9),
    (50, 0.1, 0.5), (300, 0.01, 0.95), (5, 0.5, 0.5), (200, 0.2, 0.99)])
def test_confident_rank_is_the_smallest_rank_whose_beta_tail_is_within_one_minus_confidence(n, target, confidence):
    """Catches: the tail of the wrong Beta (k and n + 1 - k swapped), the largest instead of the smallest rank,
    an off-by-one rank, or ``confidence`` used as the allowed exceedance probability instead of 1 - confidence."""
    k = confident_rank(n, target, confidence)
    assert exceed_probability(n, k, target) <= 1.0 - confidence + 1e-12
    assert k == 1 or exceed_probability(n, k - 1, target) > 1.0 - confidence


def test_five_percent_at_confidence_nine_tenths_needs_45_threshold_episodes():
    """0.95^45 = 0.099 <= 0.1 < 0.95^44 = 0.105: 45 episodes with the largest maximum as threshold, 44 cannot."""
    assert required_episodes(TARGET, CONFIDENCE) == 45 and required_episodes(TARGET) == 19
    assert confident_rank(45, TARGET, CONFIDENCE) == 45
    with pytest.raises(ValueError, match="44 nominal episodes .* needs at least 45 episodes"):
        confident_rank(44, TARGET, CONFIDENCE)
    for target, confidence in ((0.05, 0.9), (0.1, 0.95), (0.01, 0.5), (0.2, 0.99)):
        needed = required_episodes(target, confidence)
        assert (1 - target) ** needed <= 1 - confidence < (1 - target) ** (needed - 1)


# ----------------------------------------------------------------------------- errors
def test_calibrate_with_too_few_episodes_for_the_pair_names_the_count(stub):
    with pytest.raises(ValueError, match="needs at least 45 episodes"):
        stub.calibrate(uniform_episodes(torch.rand(44, STEPS)), target=TARGET, confidence=CONFIDENCE)
    with pytest.raises(ValueError, match="needs at least 22 episodes"):  # 0.9^22 = 0.098 <= 0.1 < 0.9^21
        stub.calibrate(uniform_episodes(torch.rand(21, STEPS)), target=0.1, confidence=CONFIDENCE)
    with pytest.raises(ValueError, match="confidence must be"):
        stub.calibrate(uniform_episodes(torch.rand(50, STEPS)), confidence=1.5)
    with pytest.raises(ValueError, match="confidence applies to rule='episode_false_alarm' only"):
        stub.calibrate(uniform_episodes(torch.rand(50, STEPS)), rule="max", confidence=CONFIDENCE)


@pytest.fixture
def no_training(monkeypatch):
    """Makes any PEDM training fail loudly: an input error must come before it."""
    def trained(*args, **kwargs):
        raise AssertionError("PEDM was trained before the inputs were validated")
    monkeypatch.setattr(PEDM, "_fit", trained)


def test_fit_monitor_names_the_calibration_episodes_the_pair_needs(no_training):
    """45 threshold + 5 standardisation episodes for (5 %, 0.9); the marginal rule's 24 are not enough."""
    train = linear_episodes(4, seed=0)
    with pytest.raises(ValueError, match=r"false_alarm_rate=0.05 with confidence=0.9 needs at least 50 nominal "
                                         r"calibration episodes \(45 to set the threshold, 5 to standardise"):
        fit_monitor(train, linear_episodes(49, seed=1), confidence=CONFIDENCE)
    with pytest.raises(ValueError, match="needs at least 27 nominal calibration episodes"):
        fit_monitor(train, linear_episodes(26, seed=1), false_alarm_rate=0.1, confidence=0.9)
    with pytest.raises(ValueError, match="confidence must be"):
        fit_monitor(train, linear_episodes(60, seed=1), confidence="0.9")


# ----------------------------------------------------------------------------- the guarantee over calibrations
def test_confidence_mode_holds_the_rate_over_repeated_calibrations(stub):
    """1000 calibrations, each on n = 80 fresh synthetic episodes: the alarm probability each threshold gives a
    new episode is known exactly (1 - threshold^STEPS). With confidence 0.9 at most 10 % of calibrations may give
    more than 5 %: the Beta tail at the chosen rank 79 is 0.086, and the observed share matches it within three
    binomial standard errors; the marginal rule (rank 77, its Beta tail 0.43) exceeds 5 % far more often.
    Catches: calibrate ignoring ``confidence`` (share ~0.43), the largest maximum always (0.017), a rank one too
    low (0.23) or a threshold read off the sorted maxima one place out."""
    n, repeats = 80, 1000
    g = torch.Generator().manual_seed(0)
    shares = {}
    for mode, confidence in (("confidence", CONFIDENCE), ("marginal", None)):
        exceed = 0
        for _ in range(repeats):
            stub.calibrate(uniform_episodes(torch.rand(n, STEPS, generator=g)), target=TARGET, confidence=confidence)
            exceed += 1.0 - stub.threshold_ ** STEPS > TARGET
        shares[mode] = exceed / repeats
    expected = exceed_probability(n, confident_rank(n, TARGET, CONFIDENCE), TARGET)
    margin = 3 * math.sqrt(expected * (1 - expected) / repeats)
    print(f"n={n}, {repeats} calibrations: share of calibrations above {TARGET:.0%}: confidence {CONFIDENCE} "
          f"{shares['confidence']:.3f} (Beta tail {expected:.3f}), marginal {shares['marginal']:.3f}")
    assert shares["confidence"] <= 1.0 - CONFIDENCE + 3 * math.sqrt(CONFIDENCE * (1 - CONFIDENCE) / repeats)
    assert abs(shares["confidence"] - expected) <= margin
    assert shares["marginal"] > 0.3 and shares["marginal"] > shares["confidence"] + 0.2
    assert stub.calibration_["confidence"] is None and stub.calibration_["episodes"] == n


# ----------------------------------------------------------------------------- fit_monitor end to end
def test_fit_monitor_with_confidence_fits_flags_a_weaker_actuator_and_round_trips(tmp_path):
    """Catches: fit_monitor not passing ``confidence`` to the calibration or the split, or a checkpoint that
    drops it (a loaded monitor that claims the marginal rate)."""
    monitor = fit_monitor(linear_episodes(10, seed=0), linear_episodes(60, seed=1), confidence=np.float32(0.9),
                          hidden=(32, 32), max_epochs=60, particles=20)
    calibration = monitor.calibration_
    assert type(calibration["confidence"]) is float and calibration["confidence"] == pytest.approx(0.9)
    assert (calibration["episodes"], calibration["standardisation_episodes"]) == (45, 15)
    assert calibration["false_alarm_rate"] == 0.0  # rank 45 of 45: the largest maximum
    faulty = linear_episodes(20, seed=5, gain=0.3)
    # the largest of 45 nominal maxima is a strict threshold: 25 % of these weak-actuator episodes flagged (45 % before
    # the laws of the maxima were cross-fitted on 2 x 7-8 of the 15 standardisation episodes); a threshold lost in
    # the file is 0 %
    assert monitor.predict(faulty).any(-1).float().mean() >= 0.2
    monitor.save(tmp_path / "monitor.safetensors")
    loaded = OODDetector.load(tmp_path / "monitor.safetensors")
    assert (loaded.threshold_, loaded.calibration_) == (monitor.threshold_, monitor.calibration_)
    assert torch.equal(loaded.predict(faulty), monitor.predict(faulty))
    assert loaded.predict(faulty).shape == (20, HORIZON)
