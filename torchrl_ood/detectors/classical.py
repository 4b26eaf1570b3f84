"""The paper's classical baselines: density and distance detectors on single transitions (scikit-learn).

Each detector sees one feature vector per transition, chosen by ``features``:

- ``"state"``: the state reached, s_{t+1} (so a transition is judged as soon as it lands somewhere unusual);
  the paper's GAUSSIAN, GMM, IFOREST and KNN.
- ``"transition"``: the concatenation (s_t, a_t, s_{t+1}); the paper's KNN+.

Features are z-scored with the training data's mean and standard deviation (constant columns keep unit scale),
which makes the nearest-neighbour distance independent of each dimension's units and scikit-learn's covariance
regularisation scale-free; the other scores are unchanged by it up to a constant. Fitted state is kept as
tensors (training points, mixture parameters, the trees' node arrays), so ``save`` / ``load`` write safetensors
only and rebuild the scikit-learn objects on load.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_ood.detectors.classical import KNNDetector
    >>> obs = torch.randn(4, 50, 3)
    >>> td = TensorDict({"observation": obs, "action": torch.randn(4, 50, 1),
    ...                  "next": {"observation": obs + 0.1}}, [4, 50])
    >>> KNNDetector.fit(td, features="transition").score(td).shape
    torch.Size([4, 50])
"""
from __future__ import annotations

import math

from typing import TYPE_CHECKING

import numpy as np
import torch

from torchrl_ood.data import Transitions
from torchrl_ood.detectors.base import OODDetector
from torchrl_ood.detectors.training import standardisation

if TYPE_CHECKING:
    from sklearn.ensemble import IsolationForest
    from sklearn.mixture import GaussianMixture
    from sklearn.neighbors import NearestNeighbors

FEATURES = ("state", "transition")
_EULER_GAMMA = 0.5772156649015329
_TREE_CHUNK = 16384


class _ClassicalDetector(OODDetector):
    """Shared part of the classical detectors: feature choice, z-scoring, tensor persistence.

    Subclasses implement ``_fit_features(x)``, ``_score_features(x)`` (float64 numpy arrays [N, D]) and
    ``_model_tensors()`` / ``_load_model_tensors(tensors)``.
    """

    def __init__(self, features: str = "state", **keys):
        super().__init__(**keys)
        if features not in FEATURES:
            raise ValueError(f"unknown features {features!r}; valid: {', '.join(FEATURES)}")
        self.features = features
        self.center_: torch.Tensor | None = None
        self.scale_: torch.Tensor | None = None

    def _raw_features(self, data: Transitions) -> torch.Tensor:
        if self.features == "state":
            return data.next_observation.double()
        return torch.cat([data.observation, data.action, data.next_observation], -1).double()

    def _features(self, data: Transitions) -> np.ndarray:
        return ((self._raw_features(data) - self.center_) / self.scale_).numpy()

    def _fit(self, train: Transitions, validation: Transitions | None) -> None:
        x = self._raw_features(train)
        self.center_, self.scale_ = standardisation(x)
        self._fit_features(self._features(train))

    def _score(self, data: Transitions) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(self._score_features(self._features(data))))

    def _fit_features(self, x: np.ndarray) -> None:
        raise NotImplementedError

    def _score_features(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _model_tensors(self) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def _load_model_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        raise NotImplementedError

    def _state_tensors(self) -> dict[str, torch.Tensor]:
        return {"center": self.center_, "scale": self.scale_, **self._model_tensors()}

    def _load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        dim = self.observation_dim_ if self.features == "state" else 2 * self.observation_dim_ + self.action_dim_
        center, scale = tensors["center"].double(), tensors["scale"].double()
        if center.shape != (dim,) or scale.shape != (dim,):
            raise ValueError(f"expected center/scale of shape [{dim}], got {list(center.shape)}/{list(scale.shape)}")
        self.center_, self.scale_ = center, scale
        self._load_model_tensors({k: v for k, v in tensors.items() if k not in ("center", "scale")})


class _MixtureDetector(_ClassicalDetector):
    """Shared part of GAUSSIAN and GMM: a :class:`sklearn.mixture.GaussianMixture`, score = negative
    log-likelihood; subclasses say which mixture (``_new_mixture``)."""

    _MIXTURE_ARRAYS = ("weights_", "means_", "covariances_", "precisions_cholesky_", "precisions_")

    def __init__(self, features: str = "state", **keys):
        super().__init__(features=features, **keys)
        self.mixture_: GaussianMixture | None = None

    def _new_mixture(self) -> GaussianMixture:
        raise NotImplementedError

    def _fit_features(self, x: np.ndarray) -> None:
        mixture = self._new_mixture()
        if x.shape[0] < mixture.n_components:
            raise ValueError(f"{type(self).__name__} needs at least {mixture.n_components} transitions (one per "
                             f"component), got {x.shape[0]}")
        self.mixture_ = mixture.fit(x)

    def _score_features(self, x: np.ndarray) -> np.ndarray:
        return -self.mixture_.score_samples(x)

    def _model_tensors(self) -> dict[str, torch.Tensor]:
        return {name.rstrip("_"): torch.from_numpy(np.asarray(getattr(self.mixture_, name), dtype=np.float64))
                for name in self._MIXTURE_ARRAYS}

    def _load_model_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        mixture = self._new_mixture()
        for name in self._MIXTURE_ARRAYS:
            setattr(mixture, name, tensors[name.rstrip("_")].double().numpy())
        k, d = mixture.means_.shape
        if k != mixture.n_components or d != len(self.center_) or mixture.weights_.shape != (k,):
            raise ValueError(f"mixture arrays of shape {list(mixture.means_.shape)} do not match "
                             f"{mixture.n_components} components of dim {len(self.center_)}")
        mixture.n_features_in_, mixture.converged_, mixture.n_iter_, mixture.lower_bound_ = d, True, 0, float("nan")
        self.mixture_ = mixture


class GaussianDetector(_MixtureDetector):
    """One full-covariance multivariate normal of the states; score = negative log-likelihood (paper's GAUSSIAN).

    Fitted as a one-component :class:`sklearn.mixture.GaussianMixture`: the sample mean and covariance, plus
    ``reg_covar`` on the diagonal, which keeps constant dimensions invertible.

    Args:
        reg_covar: added to the covariance's diagonal (of the z-scored features).
        features: ``"state"`` (s_{t+1}, paper) or ``"transition"`` ((s, a, s')).
        **keys: the transition keys of :class:`~torchrl_ood.detectors.base.OODDetector`.

    Fitted attributes: ``mixture_`` (the scikit-learn model), ``center_``, ``scale_``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_ood import GaussianDetector
        >>> obs = torch.randn(4, 50, 3)
        >>> td = TensorDict({"observation": obs, "action": torch.randn(4, 50, 1),
        ...                  "next": {"observation": obs + 0.1}}, [4, 50])
        >>> GaussianDetector.fit(td).mixture_.means_.shape
        (1, 3)
    """

    def __init__(self, reg_covar: float = 1e-6, features: str = "state", **keys):
        super().__init__(features=features, **keys)
        self.reg_covar = float(reg_covar)

    def _new_mixture(self) -> GaussianMixture:
        from sklearn.mixture import GaussianMixture  # on first use: import cost, issue 18

        return GaussianMixture(n_components=1, covariance_type="full", reg_covar=self.reg_covar, random_state=0)


class GMMDetector(_MixtureDetector):
    """Gaussian mixture model of the states; score = negative log-likelihood (the paper's GMM).

    Args:
        n_components: mixture components (paper appendix: 5).
        n_init: EM restarts, the best kept (appendix: 10).
        covariance_type, reg_covar, max_iter, tol: as in :class:`sklearn.mixture.GaussianMixture`
            (``reg_covar`` applies to the z-scored features).
        seed: ``random_state`` of the initialisation.
        features: ``"state"`` (s_{t+1}, paper) or ``"transition"`` ((s, a, s')).
        **keys: the transition keys of :class:`~torchrl_ood.detectors.base.OODDetector`.

    Fitted attributes: ``mixture_`` (the scikit-learn model), ``center_``, ``scale_``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_ood import GMMDetector
        >>> obs = torch.randn(4, 50, 3)
        >>> td = TensorDict({"observation": obs, "action": torch.randn(4, 50, 1),
        ...                  "next": {"observation": obs + 0.1}}, [4, 50])
        >>> det = GMMDetector.fit(td, n_components=2, n_init=1)
        >>> bool(det.score(td).mean() < det.score(td.apply(lambda x: x + 5)).mean())
        True
    """

    def __init__(self, n_components: int = 5, n_init: int = 10, covariance_type: str = "full",
                 reg_covar: float = 1e-6, max_iter: int = 100, tol: float = 1e-3, seed: int = 0,
                 features: str = "state", **keys):
        super().__init__(features=features, **keys)
        for name, value in (("n_components", n_components), ("n_init", n_init), ("max_iter", max_iter)):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if covariance_type not in ("full", "tied", "diag", "spherical"):
            raise ValueError(f"unknown covariance_type {covariance_type!r}; valid: full, tied, diag, spherical")
        self.n_components, self.n_init, self.covariance_type = int(n_components), int(n_init), covariance_type
        self.reg_covar, self.max_iter, self.tol, self.seed = float(reg_covar), int(max_iter), float(tol), int(seed)

    def _new_mixture(self) -> GaussianMixture:
        from sklearn.mixture import GaussianMixture  # on first use: import cost, issue 18

        return GaussianMixture(n_components=self.n_components, covariance_type=self.covariance_type,
                               reg_covar=self.reg_covar, max_iter=self.max_iter, tol=self.tol, n_init=self.n_init,
                               random_state=self.seed)


class KNNDetector(_ClassicalDetector):
    """Distance to the k-th nearest training point (exact search); the paper's KNN, and KNN+ with
    ``features="transition"``.

    Args:
        n_neighbors: k (paper: 1).
        features: ``"state"`` (KNN: s_{t+1}) or ``"transition"`` (KNN+: (s, a, s')).
        algorithm: scikit-learn's exact search (``"auto"``, ``"brute"``, ``"kd_tree"``, ``"ball_tree"``).
        **keys: the transition keys of :class:`~torchrl_ood.detectors.base.OODDetector`.

    Fitted attributes: ``points_`` (z-scored training points, a float64 tensor [N, D]), ``index_`` (the
    :class:`sklearn.neighbors.NearestNeighbors` over them), ``center_``, ``scale_``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_ood import KNNDetector
        >>> obs = torch.randn(4, 50, 3)
        >>> td = TensorDict({"observation": obs, "action": torch.randn(4, 50, 1),
        ...                  "next": {"observation": obs + 0.1}}, [4, 50])
        >>> float(KNNDetector.fit(td).score(td).max())  # every training point is its own nearest neighbour
        0.0
    """

    def __init__(self, n_neighbors: int = 1, features: str = "state", algorithm: str = "auto", **keys):
        super().__init__(features=features, **keys)
        if int(n_neighbors) < 1:
            raise ValueError(f"n_neighbors must be >= 1, got {n_neighbors}")
        if algorithm not in ("auto", "brute", "kd_tree", "ball_tree"):
            raise ValueError(f"unknown algorithm {algorithm!r}; valid: auto, brute, kd_tree, ball_tree")
        self.n_neighbors, self.algorithm = int(n_neighbors), algorithm
        self.points_: torch.Tensor | None = None
        self.index_: NearestNeighbors | None = None

    def _fit_features(self, x: np.ndarray) -> None:
        if x.shape[0] < self.n_neighbors:
            raise ValueError(f"KNNDetector needs at least n_neighbors={self.n_neighbors} transitions, "
                             f"got {x.shape[0]}")
        from sklearn.neighbors import NearestNeighbors  # on first use: import cost, issue 18

        self.points_ = torch.from_numpy(x)
        self.index_ = NearestNeighbors(n_neighbors=self.n_neighbors, algorithm=self.algorithm).fit(x)

    def _score_features(self, x: np.ndarray) -> np.ndarray:
        distances, _ = self.index_.kneighbors(x, n_neighbors=self.n_neighbors)
        return distances[:, -1]

    def _model_tensors(self) -> dict[str, torch.Tensor]:
        return {"points": self.points_}

    def _load_model_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        points = tensors["points"].double()
        if points.dim() != 2 or points.shape[1] != len(self.center_) or points.shape[0] < self.n_neighbors:
            raise ValueError(f"training points of shape {list(points.shape)} do not match dim {len(self.center_)}")
        self._fit_features(points.numpy())


def average_path_length(n: torch.Tensor) -> torch.Tensor:
    """c(n): the mean path length of an unsuccessful search in a binary search tree of n points (iForest paper)."""
    n = n.double()
    harmonic = torch.log(torch.clamp(n - 1, min=1)) + _EULER_GAMMA
    c = 2 * harmonic - 2 * (n - 1) / n
    return torch.where(n <= 1, 0.0, torch.where(n == 2, 1.0, c))


def forest_tensors(forest: IsolationForest) -> dict[str, torch.Tensor]:
    """The node arrays of a fitted scikit-learn ``IsolationForest`` as tensors (see :func:`forest_depth`).

    Keys: ``feature``, ``threshold``, ``left``, ``right``, ``leaf_depth`` per node of all trees, ``roots`` per tree.
    A leaf points to itself and lets everything through, so a fixed number of descents reaches it.
    """
    features, thresholds, lefts, rights, depths, roots = [], [], [], [], [], []
    offset = 0
    for tree, columns in zip(forest.estimators_, forest.estimators_features_):
        t = tree.tree_
        left, right = torch.from_numpy(t.children_left).long(), torch.from_numpy(t.children_right).long()
        index = torch.arange(t.node_count)
        leaf = left < 0
        parents = index[~leaf]
        node_depth = torch.zeros(t.node_count, dtype=torch.float64)
        for _ in range(t.max_depth):  # each pass settles one more level
            node_depth[left[parents]] = node_depth[right[parents]] = node_depth[parents] + 1
        features.append(torch.where(leaf, 0, torch.from_numpy(columns)[torch.from_numpy(t.feature).clamp(min=0)]))
        thresholds.append(torch.where(leaf, math.inf, torch.from_numpy(t.threshold)))
        lefts.append(torch.where(leaf, index, left) + offset)
        rights.append(torch.where(leaf, index, right) + offset)
        depths.append(node_depth + average_path_length(torch.from_numpy(t.n_node_samples)))
        roots.append(offset)
        offset += t.node_count
    return {"feature": torch.cat(features), "threshold": torch.cat(thresholds).double(),
            "left": torch.cat(lefts), "right": torch.cat(rights), "leaf_depth": torch.cat(depths),
            "roots": torch.tensor(roots)}


def forest_depth(trees: dict[str, torch.Tensor], x: np.ndarray) -> np.ndarray:
    """Mean isolation depth E[h(x)] of each row of ``x`` [N, D] over the trees of :func:`forest_tensors` (scikit-learn's:
    edges from the root to the leaf plus c(leaf size)); ``score_samples = -2 ** (-E[h] / c(max_samples))``."""
    x = torch.from_numpy(x)
    out = []
    for start in range(0, x.shape[0], _TREE_CHUNK):
        xb = x[start : start + _TREE_CHUNK]
        node = trees["roots"].expand(xb.shape[0], -1)
        rows = torch.arange(xb.shape[0]).unsqueeze(-1)
        while True:
            go_left = xb[rows, trees["feature"][node]] <= trees["threshold"][node]
            child = torch.where(go_left, trees["left"][node], trees["right"][node])
            if torch.equal(child, node):
                break
            node = child
        out.append(trees["leaf_depth"][node].mean(-1))
    return torch.cat(out).numpy()


FOREST_KEYS = ("feature", "threshold", "left", "right", "leaf_depth", "roots")


def load_forest_tensors(trees: dict[str, torch.Tensor], n_estimators: int, n_features: int) -> dict[str, torch.Tensor]:
    """Check stored :func:`forest_tensors` (``ValueError`` naming the problem) and return them with their dtypes."""
    n_nodes = trees["feature"].numel()
    ints = ("feature", "left", "right", "roots")
    if any(trees[k].dim() != 1 for k in FOREST_KEYS) \
            or any(trees[k].numel() != n_nodes for k in ("threshold", "left", "right", "leaf_depth")) \
            or trees["roots"].numel() != n_estimators \
            or any(trees[k].dtype != torch.int64 for k in ints) \
            or int(trees["feature"].max()) >= n_features \
            or bool(((trees["left"] < 0) | (trees["left"] >= n_nodes) | (trees["right"] < 0)
                     | (trees["right"] >= n_nodes)).any()):
        raise ValueError("inconsistent tree arrays")
    return {k: v if k in ints else v.double() for k, v in trees.items()}


class IsolationForestDetector(_ClassicalDetector):
    """Isolation forest of the states; score = negative mean isolation depth (the paper's IFOREST).

    scikit-learn grows the trees; their node arrays are then kept as tensors (``trees_``) and a transition's
    depth is computed from them in torch: the edges from the root to its leaf plus c(leaf size), as
    scikit-learn does. Hence ``score = log2(-IsolationForest.score_samples) * c(max_samples)``, and ``load``
    needs no scikit-learn object at all.

    Args:
        n_estimators: trees (paper appendix: 100; code: 50).
        max_samples: points per tree (scikit-learn's ``"auto"`` = min(256, N), or an int / fraction).
        seed: ``random_state`` of the forest.
        features: ``"state"`` (s_{t+1}, paper) or ``"transition"`` ((s, a, s')).
        **keys: the transition keys of :class:`~torchrl_ood.detectors.base.OODDetector`.

    Fitted attributes: ``trees_`` (dict of tensors: ``feature``, ``threshold``, ``left``, ``right``,
    ``leaf_depth`` per node of all trees, ``roots`` per tree), ``center_``, ``scale_``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_ood import IsolationForestDetector
        >>> obs = torch.randn(4, 50, 3)
        >>> td = TensorDict({"observation": obs, "action": torch.randn(4, 50, 1),
        ...                  "next": {"observation": obs + 0.1}}, [4, 50])
        >>> IsolationForestDetector.fit(td, n_estimators=10).trees_["roots"].shape
        torch.Size([10])
    """

    def __init__(self, n_estimators: int = 100, max_samples: int | float | str = "auto", seed: int = 0,
                 features: str = "state", **keys):
        super().__init__(features=features, **keys)
        if int(n_estimators) < 1:
            raise ValueError(f"n_estimators must be >= 1, got {n_estimators}")
        self.n_estimators, self.max_samples, self.seed = int(n_estimators), max_samples, int(seed)
        self.trees_: dict[str, torch.Tensor] | None = None

    def _fit_features(self, x: np.ndarray) -> None:
        from sklearn.ensemble import IsolationForest  # on first use: import cost, issue 18

        forest = IsolationForest(n_estimators=self.n_estimators, max_samples=self.max_samples,
                                 random_state=self.seed).fit(x)
        self.trees_ = forest_tensors(forest)

    def _score_features(self, x: np.ndarray) -> np.ndarray:
        return -forest_depth(self.trees_, x)

    def _model_tensors(self) -> dict[str, torch.Tensor]:
        return {f"trees.{k}": v for k, v in self.trees_.items()}

    def _load_model_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        self.trees_ = load_forest_tensors({k: tensors[f"trees.{k}"] for k in FOREST_KEYS}, self.n_estimators,
                                          len(self.center_))
