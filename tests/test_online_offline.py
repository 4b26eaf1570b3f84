"""Every detector of the package scores a rollout online (``OODTransform`` inside the env) as it scores the stored
rollout offline (``detector.score``), within the package's one tolerance, ``SCORE_TOLERANCE``; flags agree except
within that tolerance of the threshold.

To cover a new detector, add one entry to ``DETECTORS``: a name and a function that builds it, small and fitted,
from the nominal InvertedPendulum-v5 episodes of ``conftest.pendulum_data``.

Mutations caught (each checked to fail this test): ``OODDetector.score_step`` scoring (s', a, s) instead of
(s, a, s'); ``OODTransform._reset`` keeping the detector's per-sub-env state when an episode is reset inside a
rollout (the sequence detectors and the sequential statistics diverge); ``SCORE_TOLERANCE`` set to zero (the float32
differences are real, see its comment in ``torchrl_ood/detectors/base.py``).
"""
from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs import GymEnv, SerialEnv, TransformedEnv

from torchrl_ood import BASELINES, DEXTER, PEDM, SCORE_TOLERANCE, DEXTERCusum, EpisodeMeanRBF, OODDetector, OODTransform, \
    ResidualDetector, SequentialDetector

_TINY_PEDM = dict(hidden=(32, 32), max_epochs=5, particles=50, progress=False)


def _pedm(data: TensorDictBase, **kw) -> PEDM:
    return PEDM.fit(data, **_TINY_PEDM, **kw)


def _sequential(statistic: str, standardise: str = "global") -> Callable[[TensorDictBase], OODDetector]:
    return lambda data: SequentialDetector(_pedm(data), statistic=statistic, window=4,
                                           standardise=standardise).fit(data)


DETECTORS: dict[str, Callable[[TensorDictBase], OODDetector]] = {
    "PEDM": _pedm,
    "PEDM-pdf": lambda data: _pedm(data, scoring="pdf"),
    "PEDM-cdf": lambda data: _pedm(data, scoring="cdf"),
    "PEDM-variance": lambda data: _pedm(data, scoring="variance"),
    "PEDM-deterministic": lambda data: _pedm(data, probabilistic=False),
    "GAUSSIAN": lambda data: BASELINES["GAUSSIAN"]().fit(data),
    "GMM": lambda data: BASELINES["GMM"](n_components=2, n_init=1).fit(data),
    "IFOREST": lambda data: BASELINES["IFOREST"](n_estimators=20).fit(data),
    "KNN": lambda data: BASELINES["KNN"]().fit(data),
    "KNN+": lambda data: BASELINES["KNN+"]().fit(data),
    "LSTM": lambda data: BASELINES["LSTM"](num_layers=2, hidden_size=16, max_epochs=3).fit(data),
    "LSTM+": lambda data: BASELINES["LSTM+"](num_layers=2, hidden_size=16, max_epochs=3).fit(data),
    "RIQN": lambda data: BASELINES["RIQN"](hidden_size=16, n_cos=16, max_epochs=3).fit(data),
    "sequential-cusum": _sequential("cusum"),
    "sequential-ewma-step": _sequential("ewma", standardise="step"),
    "sequential-window": _sequential("window"),
    "DEXTER": lambda data: DEXTER.fit(data, features="catch22", window=5, n_estimators=20),
    "DEXTER_S": lambda data: DEXTER.fit(data, features="catch22", window=5, sliding=True, n_estimators=20),
    "DEXTER+C": lambda data: DEXTERCusum(DEXTER(features="catch22", window=5, n_estimators=20)).fit(data),
    "EpisodeMeanRBF": lambda data: EpisodeMeanRBF.fit(data, bank_size=64),
    "ResidualDetector": lambda data: ResidualDetector(_pedm(data)).fit(data),
}


def pendulum() -> GymEnv:
    return GymEnv("InvertedPendulum-v5")


def assert_online_matches_offline(detector: OODDetector, env) -> torch.Tensor:
    """Roll ``env`` out under ``OODTransform(detector)`` (threshold: the median offline score, so both flag
    values occur), compare with ``detector.score`` of the stored rollout; return the rollout's done flags."""
    probe = TransformedEnv(env, OODTransform(detector, threshold=0.0))
    probe.set_seed(3)
    threshold = detector.score(probe.rollout(60, break_when_any_done=False)).median().item()
    monitored = TransformedEnv(env, OODTransform(detector, threshold=threshold))
    monitored.set_seed(4)
    td = monitored.rollout(60, break_when_any_done=False)  # random actions: several episodes, resets inside
    assert td["next", "done"].sum() >= 2
    online, offline = td["next", "ood_score"].squeeze(-1), detector.score(td)
    torch.testing.assert_close(online, offline, **SCORE_TOLERANCE)
    flags = td["next", "ood_flag"].squeeze(-1)
    near = torch.isclose(offline, torch.full_like(offline, threshold), **SCORE_TOLERANCE)
    assert torch.equal(flags[~near], (offline > threshold)[~near])
    assert flags.any() and not flags.all()
    return td["next", "done"].squeeze(-1)


@pytest.fixture(scope="module", params=list(DETECTORS))
def detector(request, pendulum_data) -> OODDetector:
    torch.manual_seed(0)
    return DETECTORS[request.param](pendulum_data)


def test_online_score_equals_offline_within_tolerance(detector):
    assert_online_matches_offline(detector, pendulum())


def test_online_score_equals_offline_under_partial_resets(detector):
    """Two sub-envs whose episodes end at different steps: each reset clears only its own sub-env's state."""
    env = SerialEnv(2, pendulum)
    done = assert_online_matches_offline(detector, env)
    env.close()
    assert (done[0] != done[1]).any()  # one sub-env was reset while the other went on
