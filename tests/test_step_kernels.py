"""The compiled per-step kernels (torchrl_ood.detectors.step_kernels): every CPU step scorer equal to the batched
score for every statistic set and layer shape, NaN kept where the batched path keeps it, the SiLU's accuracy, the
kernels cached on disk and numba imported only when a scorer is built. Each test names the mutation it was seen
to fail under."""
import math
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from torchrl_ood import PEDM, SCORE_TOLERANCE, OODTransform, ResidualDetector

from test_residual import linear_episodes
from test_sequential import pendulum


@pytest.fixture(scope="module")
def uneven_pedm():
    """A base whose hidden layers differ in width (the kernels pad them to the widest)."""
    return PEDM.fit(linear_episodes(8, seed=0), hidden=(8, 12), max_epochs=20, particles=20, progress=False)


def online(scorer, data: TensorDict, batch: torch.Size):
    """The scorer's scores [E, T] and attributions [E, T, D] (None if it keeps none) over episodes [E, T]."""
    state, scores, shares = None, [], []
    for t in range(data.shape[1]):
        step = data[:, t].reshape(batch) if batch else data[0, t]
        score, state = scorer(step["observation"].contiguous(), step["action"].contiguous(),
                              step["next", "observation"].contiguous(), state)
        scores.append(score.reshape(-1))
        if hasattr(scorer, "last_attribution"):
            assert scorer.last_attribution[0] is state
            shares.append(scorer.last_attribution[1].reshape(score.numel(), -1))
    return torch.stack(scores, 1), (torch.stack(shares, 1) if shares else None)


@pytest.mark.parametrize("options", [{"statistics": ("step",), "smoothing": (0.2,)}, {"statistics": ("magnitude",)},
                                     {"statistics": ("motion", "action"), "clip": None},
                                     {"statistics": ("mewma",), "smoothing": (0.1,)},
                                     {"statistics": ("step", "action", "mewma"), "clip": 0.5}])
@pytest.mark.parametrize("batch", [torch.Size([]), torch.Size([3])])
def test_residual_scorer_equals_score_for_every_statistic_set(uneven_pedm, options, batch):
    """Both forwards (a single env: float32 weights in float64 loops; sub-envs: float64 BLAS), every statistic's
    index and the attribution's candidates against ``score`` and ``attribute``, on a base of uneven widths.

    Mutations seen to fail: the motion and action rows of the statistics' index swapped (``_SCALARS`` order in
    ``_statistic_arrays``); the clip not applied to the smoothed columns (``clip = 0.5``); the second row of a
    pair not accumulated in ``_product`` (the (s, 0) row of a single env)."""
    monitor = ResidualDetector(uneven_pedm, **options).fit(linear_episodes(12, seed=1))
    data = linear_episodes(batch.numel(), seed=2)
    scores, shares = online(monitor.step_scorer(batch, backend="numpy"), data, batch)
    torch.testing.assert_close(scores, monitor.score(data), **SCORE_TOLERANCE)
    if monitor.supports_attribution:
        torch.testing.assert_close(shares, monitor.attribute(data), **SCORE_TOLERANCE)
    else:
        assert shares is None


@pytest.mark.parametrize("options", [{}, {"aggregation": "max"}, {"scoring": "variance"}])
def test_pedm_scorer_equals_score_on_uneven_widths(options):
    """Single env and sub-envs, min / max / variance, on hidden layers of widths 8 and 12.

    Mutation seen to fail: the layers padded with ones instead of zeros (``ensemble_arrays``)."""
    pedm = PEDM.fit(linear_episodes(8, seed=0), hidden=(8, 12), max_epochs=5, particles=20, progress=False,
                    **options)
    data = linear_episodes(4, seed=3)
    for batch in (torch.Size([]), torch.Size([4])):
        scores, _ = online(pedm.step_scorer(batch, backend="numpy"), data, batch)
        torch.testing.assert_close(scores, pedm.score(data[:batch.numel()]), **SCORE_TOLERANCE)


def test_a_nan_prediction_stays_nan_for_the_transform_to_flag(uneven_pedm):
    """A score the model could not compute (NaN weights: NaN predictions) is NaN from the kernels, as from the
    batched arithmetic, so that OODTransform marks the step as a detector failure instead of trusting a number.

    Mutations seen to fail: PEDM's min over particles skipping NaN (the ``e != e`` branch of ``_particle_score``
    removed); the residual score's max skipping NaN (``v != v`` dropped in ``_statistics``)."""
    data = linear_episodes(2, seed=4)[:, 0]
    pedm = PEDM.fit(linear_episodes(8, seed=0), hidden=(8,), max_epochs=1, particles=20, progress=False)
    monitor = ResidualDetector(uneven_pedm).fit(linear_episodes(12, seed=1))
    nan_state = monitor.init_state(torch.Size([2]))
    nan_state[0, 4, 1] = math.nan  # an EWMA entry (not +inf: not latched)
    score, _ = monitor.step_scorer(torch.Size([2]), backend="numpy")(
        data["observation"], data["action"], data["next", "observation"], nan_state)
    assert math.isnan(score[0]) and math.isfinite(score[1])
    with torch.no_grad():
        pedm.net.head.weight[0, 0, 0] = math.nan  # member 0's first mean output
    score, _ = pedm.step_scorer(torch.Size([2]), backend="numpy")(data["observation"], data["action"],
                                                                 data["next", "observation"])
    assert torch.isnan(score).all()


def test_silu_is_accurate_over_the_whole_range():
    """float64 within 4e-16 of torch's SiLU in float64, float32 (PEDM's forward) within float32's own rounding
    (torch's float32 SiLU: 1.3e-7).

    Mutations seen to fail: the exponential's Taylor polynomial of degree 8 instead of 13 (float64), of degree 4
    instead of 7 (float32)."""
    import numpy as np

    from torchrl_ood.detectors.step_kernels import silu, silu32

    x = np.concatenate([np.linspace(-800.0, 800.0, 4001), np.random.default_rng(0).normal(0.0, 3.0, 4000)])
    expected = torch.nn.functional.silu(torch.from_numpy(x)).numpy()
    y = x.copy()
    silu(y, np.empty(y.size, np.int64), np.empty(y.size))
    assert np.all(np.abs(y - expected) <= 4e-16 * np.abs(expected) + 1e-300)
    y = x.astype(np.float32)
    expected = torch.nn.functional.silu(torch.from_numpy(y.astype(np.float64))).numpy()  # of the float32 inputs
    silu32(y, np.empty(y.size, np.int32), np.empty(y.size, np.float32))
    assert np.all(np.abs(y - expected) <= 2e-7 * np.abs(expected) + 2e-35)  # y < -87: y / (1 + e^87)


def test_every_kernel_is_cached_on_disk():
    """A kernel compiled anew in every process costs seconds at the first step of every job.

    Mutation seen to fail: ``cache=True`` dropped from one kernel's ``njit``."""
    from numba.core.caching import NullCache
    from numba.core.registry import CPUDispatcher

    from torchrl_ood.detectors import step_kernels

    kernels = [f for f in vars(step_kernels).values() if isinstance(f, CPUDispatcher)]
    assert len(kernels) >= 10
    assert not [k.py_func.__name__ for k in kernels if isinstance(k._cache, NullCache)]


def test_numba_is_imported_when_a_scorer_is_built_not_with_the_package():
    """Mutation seen to fail: ``residual_step`` importing ``step_kernels`` at module level."""
    code = ("import sys, torchrl_ood; from torchrl_ood import PEDM, ResidualDetector, OODTransform, fit_monitor; "
            "print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr


def test_transform_writes_the_scorers_attribution_without_recomputing_it(fitted_pedm, pendulum_data, monkeypatch):
    """OODTransform takes the attribution the numpy scorer computed with the score (``last_attribution``) and
    calls no ``state_attribution`` per step; a state the scorer did not return (here: after a reset) still gets
    its own attribution.

    Mutations seen to fail: ``_scorer_attributes`` never set (``state_attribution`` called every step); the
    ``state is self._online.state`` test dropped (the last step's shares written after a reset)."""
    monitor = ResidualDetector(fitted_pedm).fit(pendulum_data).calibrate(pendulum_data, target=0.2)
    transform = OODTransform(monitor)
    env = TransformedEnv(pendulum(), transform)
    calls = []
    original = monitor.state_attribution
    monkeypatch.setattr(monitor, "state_attribution", lambda state: calls.append(1) or original(state))
    rollout = env.rollout(20, break_when_any_done=False)
    assert not calls
    torch.testing.assert_close(rollout["next", "ood_attribution"], monitor.attribute(rollout), **SCORE_TOLERANCE)
    transform._scorer.last_attribution = (monitor.init_state(torch.Size([])), torch.full((4,), 9.0))
    assert transform._attribution(torch.Size([])).max() <= 1.0 and calls  # not the transform's state
