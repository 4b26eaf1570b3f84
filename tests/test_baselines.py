"""The paper's baselines (BASELINES): the detector contract, per baseline, on tiny InvertedPendulum-v5 data."""
import numpy as np
import pytest
import torch
from sklearn.ensemble import IsolationForest
from tensordict import TensorDict
from torchrl.envs import GymEnv, TransformedEnv

from conftest import pendulum_rollouts
from torchrl_ood import BASELINES, CheckpointError, OODDetector, OODTransform
from torchrl_ood.apps.bench_baselines import bench_baselines
from torchrl_ood.checkpoint import load_tensors, save_tensors
from torchrl_ood.data import read_transitions
from torchrl_ood.detectors.classical import GMMDetector, IsolationForestDetector, KNNDetector, average_path_length

# Small versions of every baseline: same classes and scores, fewer components / trees / layers / epochs.
TINY = {
    "GAUSSIAN": {},
    "GMM": dict(n_components=2, n_init=1),
    "IFOREST": dict(n_estimators=20),
    "KNN": {},
    "KNN+": {},
    "LSTM": dict(num_layers=2, hidden_size=16, max_epochs=6),
    "LSTM+": dict(num_layers=2, hidden_size=16, max_epochs=6),
    "RIQN": dict(hidden_size=16, n_cos=16, max_epochs=6),
}
FITTED_ATTRIBUTES = {
    "GAUSSIAN": ["mixture_", "center_", "scale_"],
    "GMM": ["mixture_", "center_", "scale_"],
    "IFOREST": ["trees_", "center_", "scale_"],
    "KNN": ["points_", "index_", "center_", "scale_"],
    "KNN+": ["points_", "index_", "center_", "scale_"],
    "LSTM": ["net", "history_", "validation_loss_"],
    "LSTM+": ["net", "history_", "validation_loss_"],
    "RIQN": ["net", "history_", "validation_loss_"],
}
NAMES = list(BASELINES)


def shifted(td, offset=3.0):
    out = td.clone()
    out["next", "observation"] = out["next", "observation"] + offset
    return out


@pytest.fixture(scope="module")
def held_out():
    return pendulum_rollouts(2, seed=1)


@pytest.fixture(scope="module")
def fitted(pendulum_data, held_out):
    return {name: BASELINES[name](**TINY[name]).fit(pendulum_data).calibrate(held_out, rule="max") for name in NAMES}


def test_names_and_paper_defaults():
    assert NAMES == ["GAUSSIAN", "GMM", "IFOREST", "KNN", "KNN+", "LSTM", "LSTM+", "RIQN"]
    gmm, forest, knn, knn_plus = (BASELINES[n]() for n in ("GMM", "IFOREST", "KNN", "KNN+"))
    assert (gmm.n_components, gmm.n_init, forest.n_estimators) == (5, 10, 100)
    assert (knn.n_neighbors, knn.features, knn_plus.features) == (1, "state", "transition")
    lstm, lstm_plus, riqn = BASELINES["LSTM"](), BASELINES["LSTM+"](), BASELINES["RIQN"]()
    assert (lstm.num_layers, lstm.hidden_size, lstm.dropout, lstm.head_size, lstm.learning_rate) == (8, 32, 0.1, 128, 0.005)
    assert (lstm.use_actions, lstm_plus.use_actions, riqn.use_actions) == (False, True, False)
    assert (riqn.hidden_size, riqn.n_cos, riqn.n_score_quantiles, riqn.learning_rate) == (64, 128, 8, 1e-3)


@pytest.mark.parametrize("name", NAMES)
def test_fitted_attributes_and_params(fitted, name):
    det = fitted[name]
    assert det.is_fitted and (det.observation_dim_, det.action_dim_) == (4, 1)
    for attribute in FITTED_ATTRIBUTES[name]:
        assert getattr(det, attribute) is not None, attribute
    assert type(det)(**det.get_params()).get_params() == det.get_params()
    assert not type(det)(**TINY[name]).is_fitted


@pytest.mark.parametrize("name", NAMES)
def test_score_shapes_and_shift(fitted, name, pendulum_data, held_out):
    det = fitted[name]
    scores = det.score(pendulum_data)
    assert scores.shape == pendulum_data.batch_size and scores.dtype == torch.float32
    assert torch.isfinite(scores).all()
    assert det.score(pendulum_data[0]).shape == (60,)
    nominal, ood = det.score(held_out), det.score(shifted(held_out))
    assert ood.median() > nominal.quantile(0.95), (ood.median(), nominal.quantile(0.95))
    assert det.predict(shifted(held_out)).float().mean() > 0.9


@pytest.mark.parametrize("name", NAMES)
def test_save_load_round_trip(fitted, name, held_out, tmp_path):
    det, path = fitted[name], tmp_path / f"{name}.safetensors"
    det.save(path)
    for loader in (type(det).load, OODDetector.load):
        loaded = loader(path)
        assert type(loaded) is type(det) and loaded.get_params() == det.get_params()
        assert loaded.threshold_ == det.threshold_
        torch.testing.assert_close(loaded.score(held_out), det.score(held_out), rtol=0, atol=0)
        torch.testing.assert_close(loaded.score(shifted(held_out)), det.score(shifted(held_out)), rtol=0, atol=0)


@pytest.mark.parametrize("name", NAMES)
def test_non_finite_inputs_score_inf(fitted, name, held_out):
    td = held_out[0].clone()
    td["observation"][3, 0] = float("nan")
    td["action"][5, 0] = float("inf")
    td["next", "observation"][7, 1] = float("-inf")
    scores = fitted[name].score(td)
    assert torch.isinf(scores[[3, 5, 7]]).all() and (scores[[3, 5, 7]] > 0).all()
    assert torch.isfinite(scores[[0, 1, 2, 4, 6, 8, 9]]).all()


@pytest.mark.parametrize("name", NAMES)
def test_fit_errors(name, pendulum_data):
    with pytest.raises(ValueError, match="empty"):
        BASELINES[name](**TINY[name]).fit(pendulum_data[:, :0])
    bad = pendulum_data.clone()
    bad["next", "observation"][1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        BASELINES[name](**TINY[name]).fit(bad)


def test_fit_errors_specific(pendulum_data):
    few = pendulum_data[0, :3]
    with pytest.raises(ValueError, match="at least 5"):
        GMMDetector.fit(few, n_components=5, n_init=1)
    with pytest.raises(ValueError, match="n_neighbors=4"):
        KNNDetector.fit(few, n_neighbors=4)
    with pytest.raises(ValueError, match="unknown features"):
        KNNDetector(features="actions")
    with pytest.raises(ValueError, match="n_estimators"):
        IsolationForestDetector(n_estimators=0)
    with pytest.raises(ValueError, match="num_layers"):
        BASELINES["LSTM"](num_layers=0)
    with pytest.raises(ValueError, match="scheduled_sampling"):
        BASELINES["RIQN"](scheduled_sampling=2.0)


@pytest.mark.parametrize("name", NAMES)
def test_load_refuses_corrupted_and_mismatched_files(fitted, name, tmp_path):
    path = tmp_path / "det.safetensors"
    fitted[name].save(path)
    blob = path.read_bytes()
    (tmp_path / "truncated").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupted"):
        OODDetector.load(tmp_path / "truncated")
    tensors, meta = load_tensors(path, kind="ood-detector")
    first = sorted(tensors)[-1]
    for label, changed in (("missing", {k: v for k, v in tensors.items() if k != first}),
                           ("reshaped", {**tensors, first: tensors[first].reshape(-1)[:-1].clone()})):
        save_tensors(tmp_path / label, changed, kind="ood-detector", metadata=meta)
        with pytest.raises(CheckpointError, match="do not match"):
            OODDetector.load(tmp_path / label)


@pytest.mark.parametrize("name", NAMES)
def test_online_equals_offline_in_oodtransform(fitted, name):
    env = TransformedEnv(GymEnv("InvertedPendulum-v5"), OODTransform(fitted[name]))
    env.set_seed(3)
    td = env.rollout(40, break_when_any_done=False)  # random actions: several episodes, each reset inside
    assert td["next", "done"].sum() >= 2
    online = td["next", "ood_score"].squeeze(-1)
    torch.testing.assert_close(online, fitted[name].score(td), rtol=1e-5, atol=1e-5)
    assert torch.equal(td["next", "ood_flag"].squeeze(-1), online > fitted[name].threshold_)


def test_isolation_depth_matches_scikit_learn(fitted, held_out):
    det = fitted["IFOREST"]
    x = det._features(read_transitions(held_out, det.keys))
    forest = IsolationForest(n_estimators=det.n_estimators, random_state=det.seed).fit(
        det._features(read_transitions(pendulum_rollouts(6), det.keys)))
    c = float(average_path_length(torch.tensor([forest.max_samples_])))
    np.testing.assert_allclose(det._score_features(x), np.log2(-forest.score_samples(x)) * c, rtol=1e-10)


def test_knn_is_exact(fitted, held_out):
    det = fitted["KNN+"]
    data = read_transitions(held_out, det.keys)
    query = torch.from_numpy(det._features(data))
    brute = torch.cdist(query, det.points_).min(-1).values
    torch.testing.assert_close(det.score(held_out).reshape(-1), brute.float())


def test_gaussian_is_the_sample_normal(fitted, pendulum_data):
    det = fitted["GAUSSIAN"]
    x = torch.from_numpy(det._features(read_transitions(pendulum_data, det.keys)))
    normal = torch.distributions.MultivariateNormal(x.mean(0), torch.cov(x.T, correction=0) + 1e-6 * torch.eye(4))
    torch.testing.assert_close(det.score(pendulum_data).reshape(-1), -normal.log_prob(x).float(), rtol=1e-4, atol=1e-4)


def test_custom_keys(pendulum_data):
    td = TensorDict({"s": pendulum_data["observation"], "a": pendulum_data["action"],
                     "next": {"s": pendulum_data["next", "observation"]}}, pendulum_data.batch_size)
    det = KNNDetector.fit(td, features="transition", observation_key="s", action_key="a", next_observation_key=("next", "s"))
    assert det.score(td).shape == td.batch_size


def test_bench_baselines_smoke():
    rows = bench_baselines(["GAUSSIAN", "KNN"], episodes=2, validation_episodes=1, test_episodes=1, steps=20,
                           online_steps=5, verbose=False)
    assert [r["detector"] for r in rows] == ["GAUSSIAN", "KNN"]
    assert all(r["fit_s"] > 0 and r["score_transitions_per_s"] > 0 and r["online_ms_per_step"] > 0 for r in rows)
    with pytest.raises(ValueError, match="unknown baselines"):
        bench_baselines(["PEDM"])
