"""The monitor's failure modes probed through the public API (issue 24, section 3): huge finite inputs,
online == offline on them, numeric arguments that are not Python floats, input validation before training,
checkpoint headers that disagree with their tensors, and what the attribution points at."""
import math

import numpy as np
import pytest
import torch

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


@pytest.mark.parametrize("onset, stuck", [(40, True), (40, False)])
def test_online_equals_offline_on_huge_values(monitor, onset, stuck):
    """One observation dim stuck at 1e30 from ``onset``, or a single 1e30 value: online and offline agree and
    both latch +inf until the episode ends. Catches: the offline path not latching (finite from the next step)."""
    episode = linear_episodes(1, seed=6)[0]
    if stuck:
        episode["observation"][onset:, 0] = 1e30
        episode["next", "observation"][onset - 1:, 0] = 1e30
    else:
        episode["next", "observation"][onset, 0] = 1e30
    offline, online = monitor.score(episode), online_scores(monitor, episode)
    first = onset - 1 if stuck else onset
    assert (offline[first:] == math.inf).all() and torch.isfinite(offline[:first]).all()
    torch.testing.assert_close(online, offline, **SCORE_TOLERANCE)
    assert int((online > monitor.threshold_).sum()) == int((offline > monitor.threshold_).sum())
