"""DEXTER, DEXTER+C and the episode-mean + RBF baseline under the detector contract: causal online scores equal the
offline ones (with partial resets), the original's scoring and write-back, persistence, NaN safety, the cache."""
import math
import subprocess
import sys

import numpy as np
import pytest
import torch
from sklearn.ensemble import IsolationForest
from tensordict import TensorDict
from torchrl.envs import SerialEnv, TransformedEnv

import torchrl_ood.detectors.dexter as dexter_module
from torchrl_ood import OODDetector, OODTransform
from torchrl_ood.data import read_transitions
from torchrl_ood.detectors.dexter import DEXTER, DEXTERCusum, window_features
from torchrl_ood.detectors.episode_mean_rbf import EpisodeMeanRBF
from torchrl_ood.envs import make_env
from torchrl_ood.metrics import auroc

torch.set_num_threads(1)


def episodes(n=4, steps=35, dim=2, seed=0, phi=0.0):
    """n episodes of AR(1) noise states (phi = 0: white), unit variance."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, steps, dim, generator=g)
    for t in range(1, steps):
        x[:, t] = phi * x[:, t - 1] + math.sqrt(1 - phi ** 2) * x[:, t]
    return TensorDict({"observation": x, "action": torch.zeros(n, steps, 1), "next": {"observation": x}}, [n, steps])


def online(detector, td, reset_at=None):
    """Scores of td's episodes [n, T] stepped together; sub-env 0 is reset at ``reset_at`` (a partial reset)."""
    n, steps = td.batch_size
    state, out = detector.init_state(torch.Size([n])), []
    for t in range(steps):
        if t == reset_at:
            state = detector.reset_state(state, torch.tensor([True] + [False] * (n - 1)))
        s, state = detector.score_step(td["observation"][:, t], td["action"][:, t], td["next", "observation"][:, t],
                                       state)
        out.append(s)
    return torch.stack(out, 1)


MAKERS = {
    "DEXTER-catch22": lambda td: DEXTER.fit(td, features="catch22", n_estimators=20),
    "DEXTER_S-catch22": lambda td: DEXTER.fit(td, features="catch22", sliding=True, n_estimators=20),
    "DEXTER+C": lambda td: DEXTERCusum(DEXTER(features="catch22", n_estimators=20)).fit(td),
    "EpisodeMeanRBF": lambda td: EpisodeMeanRBF.fit(td, bank_size=32),
}


@pytest.mark.parametrize("name", list(MAKERS))
def test_online_equals_offline_with_a_partial_reset(name):
    """Catches a buffer not reset per sub-env, a window scored before it is complete, or an offline pass that is not
    causal (a window's score must appear at its last step only)."""
    td = episodes()
    det = MAKERS[name](td)
    assert torch.equal(online(det, td), det.score(td))
    # sub-env 0 restarts at step 12: its offline equivalent is the episode cut there
    restarted = online(det, td, reset_at=12)
    assert torch.equal(restarted[0, 12:], det.score(td[0:1, 12:])[0])
    assert torch.equal(restarted[1:], det.score(td)[1:])


@pytest.mark.slow
def test_online_equals_offline_tsfresh():
    td = episodes(n=2, steps=22)
    det = DEXTER.fit(td, n_estimators=10)
    assert torch.equal(online(det, td), det.score(td))


def test_window_score_is_sklearns_negative_decision_function():
    """Catches scoring by the mean depth (the IFOREST baseline's score) instead of the original's
    mean over dimensions of -decision_function."""
    td = episodes(n=6)
    det = DEXTER.fit(td, features="catch22", n_estimators=25)
    data = read_transitions(td, det.keys)
    states, _, _, ends = det._episode_windows(data)
    values = det._imputed(window_features(det._windows(states, ends), "catch22"))
    reference = np.mean([-IsolationForest(n_estimators=25, random_state=2023).fit(values[:, d])
                        .decision_function(values[:, d]) for d in range(2)], 0)
    np.testing.assert_allclose(det._window_scores(values).numpy(), reference, atol=1e-12)


def test_causal_scores_hold_the_last_window_and_writeback_is_the_original():
    """Non-overlapping windows of 10: the causal score changes at steps 9, 19, 29 only and equals the write-back of
    the window's first step; the write-back leaves the trailing partial window (steps 30..34) unscored."""
    td = episodes()
    det = DEXTER.fit(td, features="catch22", n_estimators=20)
    causal, back = det.score(td)[0], det.score_writeback(td)[0]
    assert (causal[:9] == det.fill_score_).all()
    for start in (0, 10, 20):
        assert (back[start:start + 10] == causal[start + 9]).all()
        assert (causal[start + 9:start + 19][: min(10, 35 - start - 9)] == causal[start + 9]).all()
    assert torch.isnan(back[30:]).all()


def test_detects_time_correlated_noise():
    """Trained on white noise, DEXTER separates windows of AR(1) noise of the same variance (its point)."""
    det = DEXTER.fit(episodes(n=20, steps=100), features="catch22")
    white, ar = det.score(episodes(n=10, steps=100, seed=1)), det.score(episodes(n=10, steps=100, seed=2, phi=0.95))
    scores = torch.cat([white[:, 9:].flatten(), ar[:, 9:].flatten()])
    labels = torch.cat([torch.zeros(white[:, 9:].numel()), torch.ones(ar[:, 9:].numel())])
    assert auroc(scores, labels) > 0.9


@pytest.mark.parametrize("name", list(MAKERS))
def test_save_load_round_trip(name, tmp_path):
    td = episodes()
    det = MAKERS[name](td)
    det.calibrate(td, rule="max")
    det.save(tmp_path / "d.safetensors")
    loaded = OODDetector.load(tmp_path / "d.safetensors")
    assert type(loaded) is type(det) and torch.equal(loaded.score(td), det.score(td))


@pytest.mark.parametrize("name", list(MAKERS))
def test_non_finite_input_scores_inf_online_and_offline(name):
    td = episodes()
    det = MAKERS[name](td)
    bad = td.clone()
    bad["next", "observation"][1, 14, 0] = float("nan")
    off, on = det.score(bad), online(det, bad)
    assert off[1, 14] == math.inf and on[1, 14] == math.inf
    assert torch.equal(off, on) and not torch.isnan(off).any()


def test_in_an_env_with_partial_resets():
    """Inside OODTransform on a SerialEnv whose sub-envs end at different steps (InvertedPendulum terminates)."""
    env = make_env("cartpole", seed=0)
    data = env.rollout(60, break_when_any_done=False).unsqueeze(0)
    det = DEXTER.fit(data, features="catch22", n_estimators=10, window=5).calibrate(data, rule="max")
    batched = TransformedEnv(SerialEnv(2, lambda: make_env("cartpole", seed=0)), OODTransform(det))
    out = batched.rollout(40, break_when_any_done=False)
    assert out["next", "ood_score"].shape == (2, 40, 1) and torch.isfinite(out["next", "ood_score"]).all()


def test_feature_cache_resumes_without_extracting(tmp_path, monkeypatch):
    """The second fit reads the stored features. Catches a cache that is written but never read."""
    td = episodes()
    first = DEXTER.fit(td, features="catch22", n_estimators=10, feature_cache=str(tmp_path))
    assert list(tmp_path.glob("catch22-*.npy"))
    monkeypatch.setattr(dexter_module, "window_features", lambda *a: pytest.fail("features re-extracted"))
    second = DEXTER.fit(td, features="catch22", n_estimators=10, feature_cache=str(tmp_path))
    assert torch.equal(first.score(td), second.score(td))


def test_bad_arguments_are_clear_errors():
    with pytest.raises(ValueError, match="unknown features"):
        DEXTER(features="fft")
    with pytest.raises(ValueError, match="window must be"):
        DEXTER(window=1)
    with pytest.raises(ValueError, match="at least 10 steps"):
        DEXTER.fit(episodes(steps=5), features="catch22")
    with pytest.raises(TypeError, match="DEXTER base"):
        DEXTERCusum(EpisodeMeanRBF())


def test_import_does_not_import_the_optional_extras():
    """Catches a module-level ``import tsfresh`` (seconds of import time for every user)."""
    code = "import sys, torchrl_ood; print(any(m.split('.')[0] in ('tsfresh', 'pycatch22') for m in sys.modules))"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


def test_episode_mean_rbf_sees_a_correlated_noise_shift():
    """The running mean of AR(1) noise wanders far more than white noise's: the global term separates them."""
    det = EpisodeMeanRBF.fit(episodes(n=20, steps=100))
    white, ar = det.score(episodes(n=10, steps=100, seed=1)), det.score(episodes(n=10, steps=100, seed=2, phi=0.95))
    labels = torch.cat([torch.zeros(white.numel()), torch.ones(ar.numel())])
    assert auroc(torch.cat([white.flatten(), ar.flatten()]), labels) > 0.8
