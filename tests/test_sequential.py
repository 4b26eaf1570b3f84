"""SequentialDetector on synthetic score streams with a known change point, online vs offline, persistence, errors."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymEnv, SerialEnv, TransformedEnv

from torchrl_ood import NotFittedError, OODDetector, OODTransform, SequentialDetector
from torchrl_ood.checkpoint import CheckpointError
from torchrl_ood.metrics import detection_delay

HORIZON = 100
CHANGE = 50


class StreamScore(OODDetector):
    """Per-step stub whose score is exp(s'[0]): the log-score stream is whatever the test writes into s'[0]."""

    def _fit(self, train, validation):
        pass

    def _score(self, data):
        return data.next_observation[:, 0].exp()


def streams(n, seed, shift=0.0, change=CHANGE, horizon=HORIZON):
    """[n, horizon] transitions whose log-score is N(0, 1), plus ``shift`` from step ``change`` on."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, horizon, 1, generator=g)
    x[:, change:] += shift
    zeros = torch.zeros(n, horizon, 1)
    return TensorDict({"observation": zeros, "action": zeros, "next": {"observation": x}}, [n, horizon])


@pytest.fixture(scope="module")
def stub():
    return StreamScore.fit(streams(4, seed=0))


def calibrated(stub, statistic, target=0.05, **kw):
    detector = SequentialDetector(stub, statistic=statistic, **kw).fit(streams(100, seed=1))
    return detector.calibrate(streams(400, seed=2), rule="episode_false_alarm", target=target)


def delays(detector, data):
    flags = detector.predict(data)
    found = [detection_delay(f, CHANGE) for f in flags]
    return [d for d in found if d is not None], float(flags[:, :CHANGE].any(-1).float().mean())


# ----------------------------------------------------------------------------- detection and calibration
@pytest.mark.parametrize("statistic, kw", [("cusum", {"drift": 0.5}), ("ewma", {"alpha": 0.2}),
                                           ("window", {"window": 5})])
def test_change_point_detected_quickly_at_calibrated_false_alarms(stub, statistic, kw):
    detector = calibrated(stub, statistic, **kw)
    found, false_alarms = delays(detector, streams(200, seed=3, shift=2.0))
    assert len(found) >= 0.95 * 200
    assert torch.tensor(found, dtype=torch.float).median() <= 5
    assert false_alarms <= 0.1


def test_cusum_beats_the_per_step_detector_on_a_small_shift(stub):
    shifted = streams(200, seed=4, shift=0.75)
    cusum, _ = delays(calibrated(stub, "cusum", drift=0.25), shifted)
    per_step, _ = delays(calibrated(stub, "window", window=1), shifted)
    assert len(cusum) >= 0.9 * 200 and len(cusum) > 2 * len(per_step)
    assert torch.tensor(cusum, dtype=torch.float).median() < torch.tensor(per_step, dtype=torch.float).median()


@pytest.mark.parametrize("statistic", ["cusum", "ewma", "window"])
@pytest.mark.parametrize("target", [0.05, 0.2])
def test_false_alarm_rate_matches_target_on_held_out_nominal_streams(stub, statistic, target):
    detector = calibrated(stub, statistic, target=target)
    assert detector.calibration_["episodes"] == 400 and detector.calibration_["false_alarm_rate"] <= target
    achieved = detector.false_alarm_rate(streams(4000, seed=5))
    assert abs(achieved - target) < 0.03 + 0.1 * target


def test_step_standardisation_removes_a_nominal_trend(stub):
    def trending(n, seed, shift=0.0):
        data = streams(n, seed, shift=shift)
        data["next", "observation"][:, :20] += 3.0  # every nominal episode starts with high scores
        return data

    found = {}
    for standardise in ("global", "step"):
        detector = SequentialDetector(stub, drift=0.5, standardise=standardise).fit(trending(100, seed=1))
        detector.calibrate(trending(400, seed=2), target=0.05)
        assert abs(detector.false_alarm_rate(trending(2000, seed=5)) - 0.05) < 0.03
        found[standardise] = delays(detector, trending(200, seed=3, shift=1.0))[0]
    assert detector.location_.shape == (HORIZON + 1,) and float(detector.location_[:20].mean()) > 2.5
    assert len(found["step"]) >= 0.9 * 200 and len(found["step"]) > len(found["global"]) + 20


def test_per_step_window_one_is_a_monotone_function_of_the_base_score(stub):
    data = streams(3, seed=6)
    detector = SequentialDetector(stub, statistic="window", window=1).fit(streams(50, seed=1))
    z = (stub.score(data).log() - detector.location_) / detector.scale_
    torch.testing.assert_close(detector.score(data), z.float(), rtol=1e-5, atol=1e-5)


def test_flat_collector_batch_with_traj_ids_equals_rows(stub):
    data = streams(3, seed=7)
    detector = calibrated(stub, "cusum")
    flat = data.reshape(-1)
    flat["collector", "traj_ids"] = torch.arange(3).repeat_interleave(HORIZON)
    assert torch.equal(detector.score(flat).reshape(3, HORIZON), detector.score(data))


# ----------------------------------------------------------------------------- online == offline
def pendulum():
    return GymEnv("InvertedPendulum-v5")


@pytest.mark.parametrize("standardise", ["global", "step"])
@pytest.mark.parametrize("statistic", ["cusum", "ewma", "window"])
def test_online_in_transform_equals_offline_across_resets(pendulum_data, statistic, standardise):
    detector = SequentialDetector(StreamScore.fit(pendulum_data), statistic=statistic, window=4,
                                  standardise=standardise).fit(pendulum_data)
    detector.calibrate(pendulum_data, rule="quantile", q=0.9)
    env = TransformedEnv(pendulum(), OODTransform(detector))
    env.set_seed(0)
    td = env.rollout(80, break_when_any_done=False)
    assert td["next", "done"].sum() >= 2  # several episodes, so the state was reset in between
    assert torch.equal(td["next", "ood_score"].squeeze(-1), detector.score(td))


def test_online_pedm_under_serial_env_with_partial_resets_equals_offline(fitted_pedm, pendulum_data):
    detector = SequentialDetector(fitted_pedm, statistic="cusum", standardise="step").fit(pendulum_data)
    detector.calibrate(pendulum_data, rule="episode_false_alarm", target=0.2)
    env = TransformedEnv(SerialEnv(2, pendulum), OODTransform(detector))
    env.set_seed(1)
    td = env.rollout(60, break_when_any_done=False)
    done = td["next", "done"].squeeze(-1)
    assert (done[0] != done[1]).any()  # a sub-env was reset while the other went on
    online = td["next", "ood_score"].squeeze(-1)
    torch.testing.assert_close(online, detector.score(td))
    assert torch.equal(td["next", "ood_flag"].squeeze(-1), online > detector.threshold_)


# ----------------------------------------------------------------------------- persistence
def test_save_load_round_trip(fitted_pedm, pendulum_data, tmp_path):
    detector = SequentialDetector(fitted_pedm, statistic="ewma", alpha=0.3, standardise="step").fit(pendulum_data)
    detector.calibrate(pendulum_data, target=0.4)
    detector.save(tmp_path / "seq.safetensors")
    loaded = OODDetector.load(tmp_path / "seq.safetensors")
    assert isinstance(loaded, SequentialDetector) and loaded.get_params() == detector.get_params()
    assert (loaded.threshold_, loaded.calibration_) == (detector.threshold_, detector.calibration_)
    assert loaded.base.threshold_ == fitted_pedm.threshold_
    assert torch.equal(loaded.score(pendulum_data), detector.score(pendulum_data))
    assert torch.equal(loaded.location_, detector.location_) and loaded.location_.numel() > 1
    with pytest.raises(CheckpointError):
        StreamScore.load(tmp_path / "seq.safetensors")


# ----------------------------------------------------------------------------- bad inputs and safety
def test_unfitted_base_and_unfitted_detector_are_refused(stub):
    with pytest.raises(NotFittedError, match="base"):
        SequentialDetector(StreamScore()).fit(streams(3, seed=0))
    with pytest.raises(NotFittedError):
        SequentialDetector(stub).score(streams(1, seed=0))
    with pytest.raises(NotFittedError, match="threshold"):
        SequentialDetector(stub).fit(streams(3, seed=0)).false_alarm_rate(streams(3, seed=1))
    with pytest.raises(TypeError):
        SequentialDetector("PEDM")


@pytest.mark.parametrize("kw", [{"statistic": "sprt"}, {"standardise": "episode"}, {"drift": -1.0}, {"alpha": 0.0}, {"alpha": 1.5},
                                {"window": 0}, {"eps": -1.0}])
def test_bad_parameters(stub, kw):
    with pytest.raises(ValueError):
        SequentialDetector(stub, **kw)


@pytest.mark.parametrize("target", [0.0, 1.0, -0.1, 1.5])
def test_target_outside_unit_interval(stub, target):
    detector = SequentialDetector(stub).fit(streams(10, seed=0))
    with pytest.raises(ValueError, match="target"):
        detector.calibrate(streams(30, seed=1), target=target)


def test_too_few_calibration_episodes_warn(stub):
    detector = SequentialDetector(stub).fit(streams(10, seed=0))
    with pytest.warns(UserWarning, match="cannot guarantee"):
        detector.calibrate(streams(5, seed=1), target=0.05)
    assert detector.threshold_ == float(detector.episode_maxima(streams(5, seed=1)).max())


def test_negative_scores_need_log_scores_false(stub):
    class Signed(StreamScore):
        def _score(self, data):
            return data.next_observation[:, 0]

    base = Signed.fit(streams(2, seed=0))
    with pytest.raises(ValueError, match="log_scores=False"):
        SequentialDetector(base).fit(streams(3, seed=0))
    assert torch.isfinite(SequentialDetector(base, log_scores=False).fit(streams(3, seed=0)).score(streams(1, 1))).all()


def test_nan_in_fit_or_calibration_data_is_refused(stub):
    bad = streams(3, seed=0)
    bad["next", "observation"][1, 5] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        SequentialDetector(stub).fit(bad)
    with pytest.raises(ValueError, match="NaN"):
        SequentialDetector(stub).fit(streams(3, seed=0)).calibrate(bad)


@pytest.mark.parametrize("statistic", ["cusum", "ewma", "window"])
def test_nan_step_flags_safely_offline_and_online(stub, statistic):
    detector = calibrated(stub, statistic, window=3)
    data = streams(2, seed=8)
    data["next", "observation"][0, 10] = math.nan
    offline = detector.score(data)
    assert not torch.isnan(offline).any() and offline[0, 10] == math.inf
    assert torch.isfinite(offline[0, :10]).all() and torch.isfinite(offline[1]).all()
    if statistic == "window":
        assert torch.isfinite(offline[0, 13:]).all()  # the bad step has left the window
    else:
        assert (offline[0, 10:] == math.inf).all()  # latched until the episode is reset
    state, online = detector.init_state(torch.Size([2])), []
    for t in range(HORIZON):
        step = data[:, t]
        score, state = detector.score_step(step["observation"], step["action"], step["next", "observation"], state)
        online.append(score)
    assert torch.equal(torch.stack(online, 1), offline)
    _, own, steps = detector.reset_state(state, torch.tensor([True, False]))
    assert (own[0] == 0).all() and torch.isfinite(own).all() and steps.tolist() == [0, HORIZON]
