"""The monitor's failure modes probed through the public API (issue 24, section 3): huge finite inputs,
online == offline on them, numeric arguments that are not Python floats, input validation before training,
checkpoint headers that disagree with their tensors, and what the attribution points at."""
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_ood import PEDM, SCORE_TOLERANCE, OODDetector, fit_monitor

from test_residual import HORIZON, linear_episodes


@pytest.fixture(scope="module")
def pedm():
    return PEDM.fit(linear_episodes(12, seed=0), hidden=(16,), max_epochs=30, patience=5, particles=20,
                    progress=False)


@pytest.fixture(scope="module")
def monitor(pedm):
    return fit_monitor(None, linear_episodes(30, seed=1), base=pedm)


def online_scores(detector, episode):
    """Scores of one [T] episode stepped through the detector's step scorer, as ``OODTransform`` runs it."""
    step, state, scores = detector.step_scorer(torch.Size([])), None, []
    for t in range(episode.shape[0]):
        score, state = step(episode["observation"][t], episode["action"][t], episode["next", "observation"][t],
                            state)
        scores.append(float(score))
    return torch.tensor(scores)


# ----------------------------------------------------------------------------- huge finite inputs
@pytest.mark.parametrize("key, dim", [("observation", 0), ("action", 0)])
@pytest.mark.parametrize("value", [1e8, 3e19, 1e30])
def test_huge_finite_input_is_maximally_anomalous(monitor, key, dim, value):
    """Catches: a float32 overflow of the predicted variance whitening the residual to 0 ("nominal"), checking
    only that the inputs are finite, turning inf into 3.4e38 with a bare nan_to_num, or a far-out input whose
    ensemble disagreement whitens the residual back to nominal size (3e19 in the action scored 1.50 < 2.08)."""
    episode = linear_episodes(1, seed=5)[0]
    episode[key][10, dim] = value
    scores = monitor.score(episode)
    assert torch.isfinite(scores[:10]).all() and (scores[10:] == math.inf).all()
    assert monitor.predict(episode)[10:].all()
    assert monitor.base.score(episode)[10] > 1e10  # the base PEDM: +inf or a huge error


@pytest.mark.parametrize("stuck", [True, False])
def test_online_equals_offline_on_huge_values(monitor, stuck):
    """One observation dim stuck at 1e30 from step 40, or a single 1e30 reading at step 40 (s' of transition 39,
    s of transition 40): online and offline agree, transition 39 is flagged, and from 40 on both stay +inf
    (latched) to the episode's end. Catches: offline finite again from the next step while online stays +inf."""
    episode, onset = linear_episodes(1, seed=6)[0], 40
    stop = HORIZON if stuck else onset + 1
    episode["observation"][onset:stop, 0] = 1e30
    episode["next", "observation"][onset - 1:stop - 1, 0] = 1e30
    offline, online = monitor.score(episode), online_scores(monitor, episode)
    assert torch.isfinite(offline[:onset - 1]).all() and offline[onset - 1] > monitor.threshold_
    assert (offline[onset:] == math.inf).all()
    torch.testing.assert_close(online, offline, **SCORE_TOLERANCE)
    assert torch.equal(online > monitor.threshold_, offline > monitor.threshold_)


def test_batched_step_latches_only_the_sub_env_that_cannot_be_judged(monitor):
    """Three sub-envs stepped together, sub-env 1 with a 1e30 action at step 40: its scores are +inf from there on
    (uniform attribution), the others' scores and attributions equal the offline ones. Catches: the numpy step's
    checks (one reduction over all sub-envs) latching every sub-env, or the nominal rows taking the latched path."""
    episodes = linear_episodes(3, seed=7)
    episodes["action"][1, 40:41] = 1e30
    step, state, scores, shares = monitor.step_scorer(torch.Size([3])), None, [], []
    for t in range(HORIZON):
        score, state = step(episodes["observation"][:, t], episodes["action"][:, t],
                            episodes["next", "observation"][:, t], state)
        scores.append(score), shares.append(monitor.state_attribution(state))
    online, offline = torch.stack(scores, 1), monitor.score(episodes)
    assert (online[1, 40:] == math.inf).all() and torch.isfinite(online[[0, 2]]).all()
    torch.testing.assert_close(online, offline, **SCORE_TOLERANCE)
    torch.testing.assert_close(torch.stack(shares, 1), monitor.attribute(episodes), **SCORE_TOLERANCE)


# ----------------------------------------------------------------------------- numeric arguments
@pytest.mark.parametrize("rate", [np.float32(0.05), np.float64(0.05), torch.tensor(0.05), 0.05])
def test_false_alarm_rate_of_any_number_type_fits_and_saves(pedm, rate, tmp_path):
    """Catches: a numpy / torch rate stored as such in calibration_ (save: 'float32 is not JSON serializable')."""
    monitor = fit_monitor(None, linear_episodes(30, seed=1), rate, base=pedm)
    assert type(monitor.calibration_["target"]) is float
    monitor.save(tmp_path / "monitor.safetensors")
    loaded = OODDetector.load(tmp_path / "monitor.safetensors")
    assert loaded.calibration_["target"] == pytest.approx(0.05)


@pytest.mark.parametrize("rate", ["0.05", True, np.array([0.05, 0.1]), 1.0, 0.0, math.nan])
def test_false_alarm_rate_that_is_not_a_probability_is_refused(pedm, rate):
    with pytest.raises(ValueError, match="false_alarm_rate must be"):
        fit_monitor(None, linear_episodes(30, seed=1), rate, base=pedm)


# ----------------------------------------------------------------------------- validation before training
@pytest.fixture
def no_training(monkeypatch):
    """Makes any PEDM training fail loudly: an input error must come before it."""
    def trained(*args, **kwargs):
        raise AssertionError("PEDM was trained before the inputs were validated")
    monkeypatch.setattr(PEDM, "_fit", trained)


def _with_nan(td):
    td = td.clone()
    td["next", "observation"][3, 7, 0] = math.nan
    return td


def _other_dims(td):
    return td.set("observation", torch.cat([td["observation"], td["observation"][..., :1]], -1)).set(
        ("next", "observation"), torch.cat([td["next", "observation"], td["next", "observation"][..., :1]], -1))


@pytest.mark.parametrize("case, error, match", [
    ("nan calibration", ValueError, "nominal_calibration transitions contain NaN/Inf"),
    ("nan train", ValueError, "nominal_train transitions contain NaN/Inf"),
    ("dims", ValueError, "dims differ"),
    ("missing key", KeyError, "action"),
    ("misspelt option", TypeError, "did you mean 'hidden'"),
    ("bad smoothing", ValueError, "smoothing"),
])
def test_fit_monitor_refuses_bad_inputs_before_training(no_training, case, error, match):
    """Catches: calibration episodes checked only after the PEDM fit (minutes wasted at real sizes)."""
    train, calibration, options = linear_episodes(4, seed=0), linear_episodes(30, seed=1), {}
    if case == "nan calibration":
        calibration = _with_nan(calibration)
    elif case == "nan train":
        train = _with_nan(train)
    elif case == "dims":
        calibration = _other_dims(calibration)
    elif case == "missing key":
        calibration = calibration.exclude("action")
    elif case == "misspelt option":
        options = {"hiden": (8,)}
    else:
        options = {"smoothing": (0.0,)}
    with pytest.raises(error, match=match):
        fit_monitor(train, calibration, **options)


def test_fit_monitor_refuses_calibration_of_other_dims_than_its_base(pedm):
    with pytest.raises(ValueError, match="the base PEDM 2 / 1, nominal_calibration 3 / 1"):
        fit_monitor(None, _other_dims(linear_episodes(30, seed=1)), base=pedm)


# ----------------------------------------------------------------------------- checkpoint header vs tensors
@pytest.mark.parametrize("edit, match", [
    (lambda meta: meta["params"].update(statistics=["step"]), "'gumbel' has shape"),
    (lambda meta: meta["params"].update(smoothing=[0.2]), "'scalar_scale' has shape"),
    (lambda meta: meta["params"].update(statistics=["step", "motion", "action"]), r"shape \[9, 2\].*need \[5, 2\]"),
    (lambda meta: meta.update(observation_dim=3), "differ from the monitor's 3"),
])
def test_checkpoint_whose_header_disagrees_with_its_tensors_is_refused(monitor, tmp_path, edit, match):
    """A header edited and its digests recomputed (written again through save_tensors). Catches: loading
    statistics=['step'] against the tensors of five statistics and scoring without error."""
    from torchrl_ood.checkpoint import CheckpointError, load_tensors, save_tensors

    path = tmp_path / "monitor.safetensors"
    monitor.save(path)
    tensors, meta = load_tensors(path, kind="ood-detector")
    edit(meta)
    save_tensors(path, tensors, kind="ood-detector", metadata=meta)
    with pytest.raises(CheckpointError, match=match):
        OODDetector.load(path)


# ----------------------------------------------------------------------------- online == offline off-nominal
def test_online_equals_offline_under_a_noisy_policy(fitted_pedm, pendulum_data):
    """An unbatched env driven by a noisy policy (action noise std 1.5), 6 seeds: the rollout's online scores
    equal the offline ones within SCORE_TOLERANCE, and in fact within 2e-5 relative (measured 5.3e-6: the online
    numpy path sums its float64 products in another order than the offline torch path, and one float32 ulp of a
    statistic is amplified by the division by its Gumbel scale). Catches: the residuals computed in float32, where
    the cancellation in the action effect m(s, a) - m(s, 0) and the projections amplified the kernels' different
    summation orders (3 of 6 seeds out of tolerance, 3.7e-4 at a score of 2.93 in issue 24's probe)."""
    from torchrl.envs import GymEnv, TransformedEnv

    from torchrl_ood import OODTransform, ResidualDetector

    monitor = ResidualDetector(fitted_pedm).fit(pendulum_data).calibrate(pendulum_data, target=0.2)
    env = TransformedEnv(GymEnv("InvertedPendulum-v5"), OODTransform(monitor))
    worst = 0.0
    for seed in range(6):
        env.set_seed(seed)
        noise = torch.Generator().manual_seed(seed)
        rollout = env.rollout(60, lambda td: td.set("action", (1.5 * torch.randn(1, generator=noise)).clamp(-3, 3)),
                              break_when_any_done=False)
        online, offline = rollout["next", "ood_score"].squeeze(-1), monitor.score(rollout)
        torch.testing.assert_close(online, offline, **SCORE_TOLERANCE)
        worst = max(worst, float(((online - offline).abs() / offline.abs().clamp_min(1.0)).max()))
    assert worst <= 2e-5, worst


# ----------------------------------------------------------------------------- what the attribution points at
COUPLING = torch.tensor([[0.9, 0.0, 0.0], [0.0, 0.9, 0.0], [0.8, 0.0, 0.9]])  # s_0 drives s_2's motion
PUSH = torch.tensor([[0.0, 1.0, 0.0]])  # the actuator moves s_1


def coupled_episodes(n: int, seed: int, sensor_offset: float = 0.0, gain: float = 1.0, onset: int = 30,
                     horizon: int = 80):
    """[n, horizon] episodes of s' = COUPLING s + gain * PUSH a + noise. From ``onset`` on, the actuator has ``gain``
    (a physics fault on s_1) and the sensor of s_0 reads ``sensor_offset`` too high (a sensor fault on s_0: the
    reported s' of transition onset - 1 and every later s and s')."""
    g = torch.Generator().manual_seed(seed)
    s, obs, act, nxt = torch.randn(n, 3, generator=g), [], [], []
    for t in range(horizon):
        a = torch.randn(n, 1, generator=g)
        s_next = s @ COUPLING.T + (gain if t >= onset else 1.0) * a @ PUSH + 0.05 * torch.randn(n, 3, generator=g)
        obs.append(s.clone()), act.append(a), nxt.append(s_next.clone())
        s = s_next
    obs, act, nxt = (torch.stack(x, 1) for x in (obs, act, nxt))
    obs[:, onset:, 0] += sensor_offset
    nxt[:, onset - 1:, 0] += sensor_offset
    return TensorDict({"observation": obs, "action": act, "next": {"observation": nxt}}, [n, horizon])


@pytest.fixture(scope="module")
def coupled_monitor():
    pedm = PEDM.fit(coupled_episodes(12, seed=0), hidden=(32,), max_epochs=150, patience=10, particles=20,
                    progress=False)
    return fit_monitor(None, coupled_episodes(30, seed=1), base=pedm)


def test_attribution_names_the_mispredicted_dimension_not_the_corrupted_input(coupled_monitor):
    """A sensor offset on s_0: at its onset transition the reported s_0 jumps, so s_0's residual leads; afterwards
    the corrupted *input* s_0 makes the model mispredict s_2's motion, which s_0 drives, and the attribution names
    s_2 — what the docs say it measures (the residual dimensions), not the faulty sensor."""
    onset, episodes = 30, coupled_episodes(6, seed=2, sensor_offset=2.0)
    shares, flags = coupled_monitor.attribute(episodes), coupled_monitor.predict(episodes)
    assert (shares[:, onset - 1].argmax(-1) == 0).all() and flags[:, onset - 1].all()
    later = shares[:, onset + 2:][flags[:, onset + 2:]]
    assert len(later) > 50 and (later.argmax(-1) == 2).float().mean() > 0.9
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    claim = next(line for line in readme.splitlines() if '"ood_attribution"]' in line)
    assert "mispredict" in claim and "drive the alarm" not in claim, claim  # the README says what it measures


def test_attribution_names_the_dimension_a_physics_fault_moves(coupled_monitor):
    """A stronger actuator, which moves s_1 only: the flagged steps after the onset point at s_1."""
    onset, episodes = 30, coupled_episodes(6, seed=3, gain=3.0)
    shares, flags = coupled_monitor.attribute(episodes), coupled_monitor.predict(episodes)
    later = shares[:, onset:][flags[:, onset:]]
    assert len(later) > 50 and (later.argmax(-1) == 1).float().mean() > 0.9
