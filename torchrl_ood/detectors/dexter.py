"""DEXTER and DEXTER+C (Nasvytis et al., AAMAS 2024, "Rethinking Out-of-Distribution Detection for Reinforcement
Learning"; code: github.com/LinasNas/DEXTER), under the package's detector contract.

DEXTER cuts each episode's state sequence into windows of ``window`` steps (10 in the original), extracts a vector
of time-series features from every observation dimension of a window, and scores the window with one scikit-learn
``IsolationForest`` per dimension (100 trees): the score is the mean over dimensions of ``-decision_function``,
i.e. ``2 ** (-E[h] / c(max_samples)) - 0.5`` (higher = more anomalous; 0 is scikit-learn's inlier / outlier
boundary). Features: tsfresh's ``EfficientFCParameters`` (the original; 777 features per dimension and window,
about 150-270 ms per dimension and window on one core here), or ``features="catch22"``: the 22 catch22 features
plus mean and standard deviation (pycatch22's ``catch24``), measured about 3000x faster (docs/dexter.md). Missing
feature values (NaN, Inf) are replaced by the training mean of their column (scikit-learn's ``SimpleImputer``, as
the original). The states read are the next observations s_{t+1} of the transitions.

Causal scoring (``score``, and online in :class:`~torchrl_ood.transforms.ood.OODTransform`): the window that ends at
transition t is scored at t. With ``sliding=False`` (DEXTER) windows do not overlap (transitions 0..9, 10..19,
...) and a window's score is held until the next window completes; with ``sliding=True`` (DEXTER_S) every
transition from the ``window``-th on ends its own window. Transitions before the first complete window score
``fill_score_``, the median of the nominal window scores (a neutral value). Online, each sub-env keeps a buffer of
its last ``window`` states, reset with the episode, so the online scores equal the offline ones.

The original instead writes a window's score back onto all of its steps (not causal: the first steps of a window
would be judged on states that have not happened yet) and gives the trailing partial window no score:
:meth:`DEXTER.score_writeback` reproduces that offline, for comparison (unscored steps are NaN).

DEXTER+C (:class:`DEXTERCusum`) accumulates DEXTER's per-step scores with a one-sided CUSUM,
S_t = max(0, S_{t-1} + x_t - mu) (here in units of the nominal standard deviation: a
:class:`~torchrl_ood.detectors.sequential.SequentialDetector` with ``drift=0``, ``log_scores=False``); the original
thresholds it at the 99th percentile of per-episode maxima of bootstrapped clean episodes,
``calibrate(nominal, rule="episode_false_alarm", target=0.01)`` does it on real held-out clean episodes.

tsfresh and pycatch22 are optional: ``pip install torchrl-ood[dexter]``. They are imported when features are first
extracted, never by ``import torchrl_ood``. With ``feature_cache`` (a directory) the features of every offline batch
of windows are stored under a hash of the windows, so an interrupted benchmark resumes without re-extracting.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_ood.detectors.dexter import DEXTER
    >>> obs = torch.randn(4, 40, 3)
    >>> td = TensorDict({"observation": obs, "action": torch.zeros(4, 40, 1), "next": {"observation": obs}}, [4, 40])
    >>> dexter = DEXTER.fit(td, features="catch22", n_estimators=10)
    >>> scores = dexter.score(td)
    >>> scores.shape, bool((scores[:, :9] == dexter.fill_score_).all())
    (torch.Size([4, 40]), True)
"""
from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_ood.checkpoint import atomic_writer
from torchrl_ood.data import Transitions, episode_steps, read_transitions, split_by_episode
from torchrl_ood.detectors.base import OODDetector
from torchrl_ood.detectors.classical import (FOREST_KEYS, average_path_length, forest_depth, forest_tensors,
                                             load_forest_tensors)
from torchrl_ood.detectors.sequential import SequentialDetector

FEATURE_SETS = ("tsfresh", "catch22")


def window_features(windows: np.ndarray, features: str = "tsfresh") -> np.ndarray:
    """Time-series features of every dimension of every window: [N, W, D] float64 -> [N, D, F] float64.

    ``"tsfresh"``: tsfresh's ``EfficientFCParameters``; ``"catch22"``: catch22 plus mean and standard deviation.
    Values may be NaN or Inf (the detector imputes them).

    Example:
        >>> import numpy as np
        >>> window_features(np.random.default_rng(0).normal(size=(2, 10, 3)), "catch22").shape
        (2, 3, 24)
    """
    if features not in FEATURE_SETS:
        raise ValueError(f"unknown features {features!r}; valid: {', '.join(FEATURE_SETS)}")
    n, w, d = windows.shape
    if features == "catch22":
        import pycatch22  # optional extra torchrl-ood[dexter]: imported only when DEXTER extracts features

        values = [pycatch22.catch22_all(series.tolist(), catch24=True)["values"]
                  for series in windows.transpose(0, 2, 1).reshape(n * d, w)]
        return np.asarray(values, dtype=np.float64).reshape(n, d, -1)
    import pandas as pd  # tsfresh's input format; installed with tsfresh (the dexter extra)
    from tsfresh import extract_features  # optional extra torchrl-ood[dexter]: a heavy import, done on first use
    from tsfresh.feature_extraction import EfficientFCParameters

    frame = pd.DataFrame({"id": np.repeat(np.arange(n), w), "time": np.tile(np.arange(w), n),
                          **{f"x{k}": windows[:, :, k].reshape(-1) for k in range(d)}})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tsfresh warns on features undefined for short series (they are NaN)
        table = extract_features(frame, column_id="id", column_sort="time", n_jobs=0, disable_progressbar=True,
                                 default_fc_parameters=EfficientFCParameters())
    table = table.sort_index()
    columns = sorted(table.columns)
    per_dim = [[c for c in columns if c.startswith(f"x{k}__")] for k in range(d)]
    return np.stack([table[cols].to_numpy(np.float64) for cols in per_dim], 1)


class DEXTER(OODDetector):
    """DEXTER: time-series features of state windows, one isolation forest per dimension (see the module docstring).

    Args:
        window: steps per window (original: 10).
        sliding: every step ends a window (DEXTER_S) instead of non-overlapping windows (DEXTER).
        features: ``"tsfresh"`` (the original's ``EfficientFCParameters``) or ``"catch22"`` (faster).
        n_estimators: trees per forest (original: scikit-learn's default, 100).
        seed: ``random_state`` of the forests (original: 2023).
        feature_cache: a directory for the features of offline batches (``None``: no cache).
        **keys: the transition keys of :class:`~torchrl_ood.detectors.base.OODDetector`.

    Fitted attributes: ``forests_`` (one dict of tree tensors per dimension), ``impute_mean_`` [D * F],
    ``path_norm_`` [D] (c(max_samples) of each forest), ``fill_score_``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_ood.detectors.dexter import DEXTER
        >>> obs = torch.randn(2, 30, 2)
        >>> td = TensorDict({"observation": obs, "action": torch.zeros(2, 30, 1), "next": {"observation": obs}}, [2, 30])
        >>> dexter = DEXTER.fit(td, features="catch22", sliding=True, n_estimators=5)
        >>> score, state = dexter.score_step(obs[:, 0], torch.zeros(2, 1), obs[:, 0])
        >>> score.shape, state[0].shape  # each sub-env's buffer of its last 10 states
        (torch.Size([2]), torch.Size([2, 10, 2]))
    """

    sequential = True

    def __init__(self, window: int = 10, sliding: bool = False, features: str = "tsfresh", n_estimators: int = 100,
                 seed: int = 2023, feature_cache: str | None = None, **keys):
        super().__init__(**keys)
        if int(window) < 2:
            raise ValueError(f"window must be >= 2 steps, got {window}")
        if features not in FEATURE_SETS:
            raise ValueError(f"unknown features {features!r}; valid: {', '.join(FEATURE_SETS)}")
        if int(n_estimators) < 1:
            raise ValueError(f"n_estimators must be >= 1, got {n_estimators}")
        self.window, self.sliding, self.features = int(window), bool(sliding), features
        self.n_estimators, self.seed = int(n_estimators), int(seed)
        self.feature_cache = None if feature_cache is None else str(feature_cache)
        self.forests_: list[dict[str, torch.Tensor]] | None = None
        self.impute_mean_: torch.Tensor | None = None
        self.path_norm_: torch.Tensor | None = None
        self.fill_score_: float | None = None

    # ----------------------------------------------------------------------------------------- windows
    def _ends(self, length: int) -> torch.Tensor:
        """The steps at which a window ends in an episode of ``length`` steps."""
        first = self.window - 1
        return torch.arange(first, max(first, length), 1 if self.sliding else self.window)

    def _episode_windows(self, data: Transitions):
        """Padded states [E, T, D], per-row (episode, step), and the (episode, end) of every complete window."""
        episode, step = episode_steps(data.episode.cpu())
        n_episodes = int(episode.max()) + 1 if len(step) else 0
        lengths = torch.bincount(episode, minlength=n_episodes)
        states = torch.zeros(n_episodes, int(lengths.max()) if len(step) else 0, data.next_observation.shape[-1],
                             dtype=torch.float64)
        states[episode, step] = data.next_observation.cpu().double()
        ends = [(e, t) for e in range(n_episodes) for t in self._ends(int(lengths[e])).tolist()]
        ends = torch.tensor(ends, dtype=torch.long).reshape(-1, 2)
        return states, episode, step, ends

    def _windows(self, states: torch.Tensor, ends: torch.Tensor) -> np.ndarray:
        offsets = torch.arange(-self.window + 1, 1)
        return states[ends[:, :1], ends[:, 1:] + offsets].numpy()  # [N, W, D]

    def _features(self, windows: np.ndarray, cache: bool) -> np.ndarray:
        if not cache or self.feature_cache is None:
            return window_features(windows, self.features)
        digest = hashlib.sha256(np.ascontiguousarray(windows).tobytes() + repr(windows.shape).encode()).hexdigest()
        path = Path(self.feature_cache) / f"{self.features}-{digest}.npy"
        if path.is_file():
            return np.load(path)
        values = window_features(windows, self.features)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_writer(path) as f:
            np.save(f, values)
        return values

    def _imputed(self, values: np.ndarray) -> np.ndarray:
        flat = values.reshape(len(values), -1)
        flat = np.where(np.isfinite(flat), flat, self.impute_mean_.numpy())
        return flat.reshape(values.shape)

    def _window_scores(self, values: np.ndarray) -> torch.Tensor:
        """Scores [N] (float64) of windows with features [N, D, F]: mean over dims of ``-decision_function``."""
        x = self._imputed(values)
        per_dim = [2.0 ** (-forest_depth(trees, np.ascontiguousarray(x[:, d])) / float(self.path_norm_[d])) - 0.5
                   for d, trees in enumerate(self.forests_)]
        return torch.from_numpy(np.mean(per_dim, 0)) if per_dim else torch.zeros(len(values), dtype=torch.float64)

    # ----------------------------------------------------------------------------------------- fitting
    def _fit(self, train: Transitions, validation: Transitions | None) -> None:
        states, _, _, ends = self._episode_windows(train)
        if len(ends) < 2:
            raise ValueError(f"DEXTER needs nominal episodes of at least {self.window} steps (one window each) and "
                             f"at least 2 windows; got {len(ends)}")
        from sklearn.ensemble import IsolationForest  # on first use: import cost, issue 18
        from sklearn.impute import SimpleImputer

        values = self._features(self._windows(states, ends), cache=True)
        flat = values.reshape(len(values), -1)
        imputer = SimpleImputer(strategy="mean", keep_empty_features=True).fit(np.where(np.isfinite(flat), flat, np.nan))
        self.impute_mean_ = torch.from_numpy(imputer.statistics_.astype(np.float64))
        x = self._imputed(values)
        self.forests_, norms = [], []
        for d in range(x.shape[1]):
            forest = IsolationForest(n_estimators=self.n_estimators, random_state=self.seed).fit(x[:, d])
            self.forests_.append(forest_tensors(forest))
            norms.append(float(average_path_length(torch.tensor([forest.max_samples_]))))
        self.path_norm_ = torch.tensor(norms, dtype=torch.float64)
        self.fill_score_ = float(self._window_scores(values).median())

    def _require_fitted(self):
        super()._require_fitted()
        if self.forests_ is None:
            raise ValueError("this DEXTER has fitted dimensions but no forests: load it from a complete file")

    # ----------------------------------------------------------------------------------------- offline
    def _scored_windows(self, data: Transitions):
        states, episode, step, ends = self._episode_windows(data)
        at_end = torch.full(states.shape[:2], float("nan"), dtype=torch.float64)
        if len(ends):
            at_end[ends[:, 0], ends[:, 1]] = self._window_scores(self._features(self._windows(states, ends), True))
        return at_end, episode, step

    def _score(self, data: Transitions) -> torch.Tensor:
        at_end, episode, step = self._scored_windows(data)
        last_end = step if self.sliding else (step + 1) // self.window * self.window - 1
        scored = last_end >= self.window - 1
        return torch.where(scored, at_end[episode, last_end.clamp_min(0)], self.fill_score_)

    def score_writeback(self, transitions) -> torch.Tensor:
        """The original's offline scores: each window's score on every step of the window (the first window's on
        its first steps when ``sliding``); the trailing partial window is NaN (the original leaves it unscored)."""
        self._require_fitted()
        data, finite = self._finite_inputs(read_transitions(transitions, self.keys))
        at_end, episode, step = self._scored_windows(data)
        first = self.window - 1
        end = step.clamp_min(first) if self.sliding else step // self.window * self.window + first
        inside = end < at_end.shape[1]
        scores = torch.where(inside, at_end[episode, end.clamp_max(at_end.shape[1] - 1)], float("nan")).float()
        if finite is not None:
            scores = torch.where(finite, scores, float("inf"))
        return scores.reshape(transitions.batch_size)

    # ----------------------------------------------------------------------------------------- online
    def init_state(self, batch_shape: torch.Size):
        """(last ``window`` states [*batch, W, D], steps taken [*batch], held window score [*batch])."""
        self._require_fitted()
        return (torch.zeros(*batch_shape, self.window, self.observation_dim_, dtype=torch.float64),
                torch.zeros(batch_shape, dtype=torch.long), torch.zeros(batch_shape, dtype=torch.float64))

    def reset_state(self, state, mask: torch.Tensor | None):
        if mask is None:
            return tuple(torch.zeros_like(s) for s in state)
        buffer, count, held = state
        mask = mask.reshape(count.shape).cpu()
        return buffer.masked_fill(mask[..., None, None], 0.0), count.masked_fill(mask, 0), held.masked_fill(mask, 0.0)

    def _score_step(self, data: Transitions, state):
        n = len(data)
        if state is None:
            state = self.init_state(torch.Size([n]))
        shapes = [s.shape for s in state]
        buffer, count, held = (s.reshape(n, *s.shape[len(shapes[1]):]) for s in state)
        buffer = torch.cat([buffer[:, 1:], data.next_observation.cpu().double().unsqueeze(1)], 1)
        count = count + 1
        due = (count >= self.window) & (self.sliding | (count % self.window == 0))
        if bool(due.any()):
            held = held.clone()
            held[due] = self._window_scores(self._features(buffer[due].numpy(), cache=False))
        scores = torch.where(count >= self.window, held, self.fill_score_)
        return scores, tuple(s.reshape(shape) for s, shape in zip((buffer, count, held), shapes))

    # ----------------------------------------------------------------------------------------- persistence
    def _state_tensors(self) -> dict[str, torch.Tensor]:
        tensors = {f"forest{d}.{k}": v for d, trees in enumerate(self.forests_) for k, v in trees.items()}
        tensors.update(impute_mean=self.impute_mean_, path_norm=self.path_norm_,
                       fill_score=torch.tensor([self.fill_score_], dtype=torch.float64))
        return tensors

    def _load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        dims = self.observation_dim_
        mean = tensors["impute_mean"].double()
        if mean.dim() != 1 or mean.numel() % dims or tensors["path_norm"].numel() != dims:
            raise ValueError(f"imputation / normalisation sizes do not fit {dims} observation dims")
        n_features = mean.numel() // dims
        self.forests_ = [load_forest_tensors({k: tensors[f"forest{d}.{k}"] for k in FOREST_KEYS}, self.n_estimators,
                                             n_features) for d in range(dims)]
        self.impute_mean_, self.path_norm_ = mean, tensors["path_norm"].double()
        self.fill_score_ = float(tensors["fill_score"][0])


class DEXTERCusum(SequentialDetector):
    """DEXTER+C: a one-sided CUSUM over DEXTER's per-step scores, S_t = max(0, S_{t-1} + (x_t - mu) / sigma).

    mu and sigma are the mean and standard deviation of DEXTER's per-step scores on nominal episodes: the original's
    CUSUM with the nominal mean as reference value, divided by sigma (which changes no alarm). ``fit(train,
    validation)`` fits an unfitted DEXTER on ``train`` and mu / sigma on ``validation`` (without it: on a held-out
    fifth of the training episodes); a fitted DEXTER is kept and mu / sigma come from ``train``. Calibrate with
    ``rule="episode_false_alarm"`` (the original: ``target=0.01`` on bootstrapped clean episodes).

    Args:
        base: a :class:`DEXTER` (fitted or not; the dict form is what checkpoints store).
        **kwargs: :class:`~torchrl_ood.detectors.sequential.SequentialDetector`'s, defaulting to ``statistic="cusum"``,
            ``drift=0``, ``log_scores=False``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> obs = torch.randn(6, 30, 2)
        >>> td = TensorDict({"observation": obs, "action": torch.zeros(6, 30, 1), "next": {"observation": obs}}, [6, 30])
        >>> cusum = DEXTERCusum(DEXTER(features="catch22", n_estimators=5)).fit(td)
        >>> cusum.statistic, cusum.drift, bool((cusum.score(td) >= 0).all())
        ('cusum', 0.0, True)
    """

    def __init__(self, base: DEXTER | dict, **kwargs):
        kwargs = {"statistic": "cusum", "drift": 0.0, "log_scores": False, **kwargs}
        super().__init__(base, **kwargs)
        if not isinstance(self.base, DEXTER):
            raise TypeError(f"DEXTERCusum needs a DEXTER base, got {type(self.base).__name__}")

    def _fit(self, train: Transitions, validation: Transitions | None) -> None:
        if not self.base.is_fitted:
            if validation is None:
                train, validation = split_by_episode(train, 0.2, torch.Generator().manual_seed(self.base.seed))
            self.base.fit(_as_tensordict(train, self.base.keys))
            train = validation
        super()._fit(train, None)


def _as_tensordict(data: Transitions, keys) -> TensorDict:
    """Flat transitions (with their episode ids) as the TensorDict that ``fit`` reads with ``keys``."""
    td = TensorDict({"collector": {"traj_ids": data.episode}}, [len(data)])
    for key, value in zip((keys.observation, keys.action, keys.next_observation), data[:3]):
        td.set(key, value)
    return td
