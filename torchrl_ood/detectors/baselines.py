"""``BASELINES``: the paper's baseline detectors by the names of its tables, as factories of unfitted detectors.

Each value is a :func:`functools.partial` of a detector class with the settings of docs/baselines.md; call it with
no arguments, or with keyword overrides (``BASELINES["LSTM"](max_epochs=20)``).

Example:
    >>> from torchrl_ood.detectors.baselines import BASELINES
    >>> list(BASELINES)
    ['GAUSSIAN', 'GMM', 'IFOREST', 'KNN', 'KNN+', 'LSTM', 'LSTM+', 'RIQN']
    >>> BASELINES["KNN+"]().features
    'transition'
"""
from __future__ import annotations

from functools import partial

from torchrl_ood.detectors.classical import GaussianDetector, GMMDetector, IsolationForestDetector, KNNDetector
from torchrl_ood.detectors.recurrent import LSTMDetector, RIQNDetector

BASELINES = {
    "GAUSSIAN": partial(GaussianDetector),
    "GMM": partial(GMMDetector, n_components=5, n_init=10),
    "IFOREST": partial(IsolationForestDetector, n_estimators=100),
    "KNN": partial(KNNDetector, n_neighbors=1, features="state"),
    "KNN+": partial(KNNDetector, n_neighbors=1, features="transition"),
    "LSTM": partial(LSTMDetector, use_actions=False, progress=False),
    "LSTM+": partial(LSTMDetector, use_actions=True, progress=False),
    "RIQN": partial(RIQNDetector, progress=False),
}
