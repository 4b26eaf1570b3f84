"""AR-noise transforms (DEXTER's ARNO / ARNS / ARTS): the process's sign and scale, the white-to-AR switch at the
onset, partial resets, and that the state variant drives the dynamics."""
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from torchrl_ood.envs import make_env
from torchrl_ood.transforms import ARObservationNoise, ARProcess, ARStateNoise, InjectionSchedule

torch.set_num_threads(1)


def _autocorr(x: torch.Tensor, lag: int) -> float:
    """Pooled lag-``lag`` autocorrelation of streams x [T, S] (unit variance assumed)."""
    return float((x[lag:] * x[:-lag]).mean() / x.square().mean())


def _stream(coefficients, steps=2000, streams=64):
    source, gen = ARProcess(coefficients), torch.Generator().manual_seed(0)
    history, out = source.start((streams,), gen), []
    for _ in range(steps):
        x, history = source.step(history, gen)
        out.append(x)
    return torch.stack(out)


def test_ar_process_sign_and_unit_variance():
    """phi = +0.95 gives lag-1 correlation +0.95 at unit variance. Catches the recursion run with statsmodels' lag
    polynomial sign (x_t = -phi x_{t-1} + e: correlation -0.95) and unit innovations (variance 1 / (1 - phi^2) = 10)."""
    x = _stream((0.95,))
    assert _autocorr(x, 1) == pytest.approx(0.95, abs=0.02)
    assert float(x.var()) == pytest.approx(1.0, abs=0.15)
    lag2 = _stream((0.0, 0.95))
    assert abs(_autocorr(lag2, 1)) < 0.05 and _autocorr(lag2, 2) == pytest.approx(0.95, abs=0.02)
    assert float(lag2.var()) == pytest.approx(1.0, abs=0.15)


def test_ar_process_starts_stationary():
    """The first draw already has unit variance. Catches starting the lags at zero (variance 1 - 0.95^2 = 0.1)."""
    source, gen = ARProcess((0.95,)), torch.Generator().manual_seed(1)
    x, _ = source.step(source.start((20000,), gen), gen)
    assert float(x.var()) == pytest.approx(1.0, abs=0.05)


def test_non_stationary_and_bad_scale_are_clear_errors():
    with pytest.raises(ValueError, match="not stationary"):
        ARProcess((1.2,))
    with pytest.raises(ValueError, match="scale must be finite"):
        ARObservationNoise((0.95,), scale=-1.0)
    env = make_env("cartpole")
    with pytest.raises(ValueError, match="scale has 3 values"):
        TransformedEnv(env, ARObservationNoise((0.95,), scale=[1.0, 1.0, 1.0]), auto_unwrap=False).reset()
    with pytest.raises(ValueError, match="nq=2"):
        TransformedEnv(make_env("cartpole"), ARStateNoise((0.95,), scale=[1.0, 1.0, 1.0]), auto_unwrap=False).reset()


def _noise_on_dummy_data(onset=50, steps=100, batch=400, scale=2.0):
    t = ARObservationNoise((0.95,), scale, replace=True, seed=0, schedule=InjectionSchedule(step=onset))
    td = TensorDict({"observation": torch.zeros(batch, 1)}, [batch])
    t._reset(td, td.clone())
    out, labels = [], []
    for _ in range(steps):
        nxt = t._step(td, TensorDict({"observation": torch.zeros(batch, 1)}, [batch]))
        out.append(nxt["observation"][:, 0] / scale)
        labels.append(nxt["ood_label"][:, 0])
    return torch.stack(out), torch.stack(labels)


def test_white_before_the_onset_correlated_after_at_the_same_scale():
    """Catches AR noise before the onset (the detectors are fitted on white noise of the same strength), a scale
    that changes at the onset, and labels off by one."""
    x, labels = _noise_on_dummy_data()
    assert not labels[:50].any() and labels[50:].all()
    before, after = x[:50], x[50:]
    assert abs(_autocorr(before, 1)) < 0.05 and _autocorr(after, 1) == pytest.approx(0.95, abs=0.03)
    assert float(before.var()) == pytest.approx(1.0, abs=0.1) and float(after.var()) == pytest.approx(1.0, abs=0.15)


def test_observation_noise_adds_to_the_observation_and_magnitude_scales_it():
    """Catches replacing instead of adding (ARNO) and ignoring the schedule's magnitude."""
    t = ARObservationNoise((0.95,), 0.5, seed=0, schedule=InjectionSchedule(step=0, magnitude=0.0))
    td = TensorDict({"observation": torch.full((3, 2), 7.0)}, [3])
    t._reset(td, td.clone())
    assert torch.equal(t._step(td, td.clone())["observation"], td["observation"])
    t = ARObservationNoise((0.95,), 0.5, seed=0)
    t._reset(td, td.clone())
    obs = t._step(td, td.clone())["observation"]
    assert (obs != 7.0).all() and (obs - 7.0).abs().max() < 4.0


def test_partial_reset_restarts_only_the_reset_sub_envs():
    """Catches a reset that re-noises the first observation of sub-envs that were not reset."""
    t = ARObservationNoise((0.95,), 1.0, seed=0)
    td = TensorDict({"observation": torch.zeros(2, 3)}, [2])
    t._reset(td, td.clone())
    t._step(td, td.clone())
    partial = td.clone().set("_reset", torch.tensor([[True], [False]]))
    out = t._reset(partial, TensorDict({"observation": torch.zeros(2, 3)}, [2]))
    assert (out["observation"][0] != 0).all() and (out["observation"][1] == 0).all()


def test_state_noise_drives_the_dynamics():
    """ARNS changes the trajectory through the physics (the observation is not touched directly); a zero scale
    changes nothing. Catches noise written to the observation only, or not forwarded (mj_forward)."""
    def rollout(scale):
        env = TransformedEnv(make_env("cartpole", seed=0), ARStateNoise((0.95,), scale, seed=0), auto_unwrap=False)
        env.set_seed(0)
        return env.rollout(20, lambda td: td.set("action", torch.zeros(1)), break_when_any_done=False)
    clean, zero, noisy = rollout(0.0), rollout([0.0, 0.0]), rollout([0.0, 0.02])
    assert torch.equal(clean["next", "observation"], zero["next", "observation"])
    changed = (noisy["next", "observation"] - clean["next", "observation"]).abs()
    assert changed[:, 1].max() > 1e-3  # the pole angle moved
    assert noisy["next", "ood_label"].all()


def test_state_noise_with_qvel():
    env = TransformedEnv(make_env("cartpole", seed=0), ARStateNoise((0.95,), [0.0, 0.0, 0.0, 0.1], seed=0),
                         auto_unwrap=False)
    td = env.rollout(5, lambda td: td.set("action", torch.zeros(1)), break_when_any_done=False)
    assert np.isfinite(td["next", "observation"].numpy()).all()
