import pickle

import pytest
import torch
from tensordict import TensorDict

from torchrl_ood import CheckpointError, NotFittedError, OODDetector, PEDM
from torchrl_ood.data import TransitionKeys, episode_ids, read_transitions

TINY = dict(hidden=(32, 32), max_epochs=4, patience=2, particles=20, progress=False)


def shifted(td, offset=3.0):
    out = td.clone()
    out["next", "observation"] = out["next", "observation"] + offset
    return out


def test_classmethod_and_instance_fit_both_return_fitted(pendulum_data):
    a = PEDM.fit(pendulum_data, **TINY)
    b = PEDM(**TINY).fit(pendulum_data)
    assert isinstance(a, PEDM) and a.is_fitted and b.is_fitted
    torch.testing.assert_close(a.score(pendulum_data), b.score(pendulum_data))


def test_members_are_batched_and_bootstrapped(fitted_pedm):
    net = fitted_pedm.net
    assert net.hidden[0].weight.shape == (5, 4 + 1, 32)  # [B, in, out]: one baddbmm for all members
    assert not torch.equal(net.hidden[0].weight[0], net.hidden[0].weight[1])


def test_seeded_fit_is_reproducible_and_seed_matters(pendulum_data):
    a, b = PEDM.fit(pendulum_data, seed=3, **TINY), PEDM.fit(pendulum_data, seed=3, **TINY)
    c = PEDM.fit(pendulum_data, seed=4, **TINY)
    assert torch.equal(a.score(pendulum_data), b.score(pendulum_data))
    assert not torch.equal(a.score(pendulum_data), c.score(pendulum_data))


def test_best_validation_weights_restored(pendulum_data):
    """After fit, each member holds the weights of its best held-out epoch: re-scoring the validation set with the
    fitted network gives each member's best recorded MSE, not its last epoch's.

    Mutation caught: deleting ``stopper.restore()`` at the end of ``detectors.training.train_epochs`` (the network
    then keeps its last epoch's weights, whose held-out MSE is worse for at least one member here: a learning rate
    large enough that training oscillates).
    """
    train, validation = pendulum_data[:5], pendulum_data[5:]
    det = PEDM.fit(train, validation, hidden=(32, 32), learning_rate=0.03, max_epochs=12, patience=12,
                   particles=20, progress=False)
    per_epoch = torch.tensor([h["val_mse"] for h in det.history_])  # [epochs, members]
    best = per_epoch.min(0).values
    torch.testing.assert_close(torch.tensor(det.validation_mse_), best)
    assert (per_epoch[-1] > best * 1.01).any()  # the last epoch is not the best one for some member
    data = read_transitions(validation, det.keys)
    rescored = det._member_mse(det._inputs(data), det._targets(data))
    torch.testing.assert_close(rescored, best, rtol=1e-5, atol=1e-7)


def test_early_stopping_with_patience(pendulum_data):
    # A learning rate that cannot improve the held-out error: stop after the first epoch + patience.
    det = PEDM.fit(pendulum_data, hidden=(8,), learning_rate=1e-12, max_epochs=50, patience=3, progress=False)
    assert len(det.history_) == 4


def test_scores_higher_on_shifted_transitions(fitted_pedm, pendulum_data):
    nominal, shifted_scores = fitted_pedm.score(pendulum_data), fitted_pedm.score(shifted(pendulum_data))
    assert nominal.shape == pendulum_data.batch_size and nominal.dtype == torch.float32
    assert shifted_scores.median() > 10 * nominal.median()


def test_deterministic_members_score_their_prediction_error(pendulum_data):
    det = PEDM.fit(pendulum_data, probabilistic=False, members=3, **TINY)
    data = read_transitions(pendulum_data.reshape(-1), det.keys)
    mean, var = det.predict_delta(data)
    assert torch.equal(var, torch.zeros_like(var))
    mse = (mean - det._targets(data)).square().mean(-1)  # [B, N]: each member's prediction error
    torch.testing.assert_close(det.score(pendulum_data).reshape(-1), mse.amin(0))
    with pytest.raises(ValueError, match="probabilistic=True"):
        PEDM(probabilistic=False, scoring="pdf")


def test_folded_input_layer_equals_explicit_normalisation_and_follows_weight_edits(pendulum_data):
    from torchrl_ood.scores import aggregate, particle_bank, particle_errors

    det = PEDM.fit(pendulum_data, **TINY)
    data = read_transitions(pendulum_data.reshape(-1), det.keys)

    def explicit_scores():  # the unfolded model: z-score the inputs, run the ensemble's own first layer
        x = det._inputs(data).unsqueeze(0).expand(det.members, -1, -1)
        mean, logvar = det.net(x)
        errors = particle_errors(mean, logvar.exp(), det._targets(data), particle_bank(det.noise))
        return aggregate(errors, det.aggregation)

    with torch.no_grad():
        torch.testing.assert_close(det.score(pendulum_data).reshape(-1), explicit_scores())
        det.net.hidden[0].weight.mul_(1.5)  # an in-place edit (as an optimizer step makes) must reach the scores
        det.input_std.mul_(2.0)
        torch.testing.assert_close(det.score(pendulum_data).reshape(-1), explicit_scores())


@pytest.mark.parametrize("scoring", ["sampling", "pdf", "cdf", "variance"])
@pytest.mark.parametrize("aggregation", ["min", "median", "quantile"])
def test_every_score_and_aggregation(fitted_pedm, pendulum_data, scoring, aggregation):
    det = PEDM(scoring=scoring, aggregation=aggregation, quantile=0.1, **TINY)
    # The same fitted network under another score: load the fitted weights into a detector configured otherwise.
    det.observation_dim_, det.action_dim_ = 4, 1
    det._load_state_tensors(fitted_pedm._state_tensors() | {"noise": fitted_pedm.noise[:, :20]})
    scores = det.score(pendulum_data)
    assert torch.isfinite(scores).all() and scores.shape == pendulum_data.batch_size
    if scoring != "variance":  # the variance ignores the observed outcome
        assert det.score(shifted(pendulum_data)).mean() > scores.mean()


def test_constant_observation_dimension_is_guarded(pendulum_data):
    td = pendulum_data.clone()
    td["observation"] = torch.cat([td["observation"], torch.ones(*td.batch_size, 1)], -1)
    td["next", "observation"] = torch.cat([td["next", "observation"], torch.ones(*td.batch_size, 1)], -1)
    det = PEDM.fit(td, **TINY)
    assert det.input_std[4] == 1.0 and det.delta_std[4] == 1.0
    assert torch.isfinite(det.score(td)).all()


def test_calibrate_and_predict(fitted_pedm, pendulum_data):
    det = PEDM.fit(pendulum_data, **TINY)
    with pytest.raises(NotFittedError, match="calibrate"):
        det.predict(pendulum_data)
    det.calibrate(pendulum_data, rule="max")
    assert det.threshold_ == pytest.approx(float(det.score(pendulum_data).max()))
    assert not det.predict(pendulum_data).any()
    assert det.predict(shifted(pendulum_data)).float().mean() > 0.9
    assert det.calibrate(pendulum_data, rule="mean").threshold_ < det.calibrate(pendulum_data, rule="k_max").threshold_


def test_non_finite_transitions_score_inf(fitted_pedm, pendulum_data):
    td = pendulum_data[0].clone()
    td["observation"][3, 0] = float("nan")
    td["action"][5, 0] = float("inf")
    td["next", "observation"][7, 1] = float("-inf")
    scores = fitted_pedm.score(td)
    assert torch.isinf(scores[[3, 5, 7]]).all() and torch.isfinite(scores[[0, 1, 2, 4, 6]]).all()


def test_fit_bad_input(pendulum_data):
    with pytest.raises(ValueError, match="empty"):
        PEDM.fit(pendulum_data[:, :0], **TINY)
    one_episode = pendulum_data[0].clone()
    one_episode["next", "done"].zero_()
    with pytest.raises(ValueError, match="at least 2 episodes"):
        PEDM.fit(one_episode, **TINY)
    bad = pendulum_data.clone()
    bad["action"][0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        PEDM.fit(bad, **TINY)
    with pytest.raises(KeyError, match="action"):
        PEDM.fit(pendulum_data.exclude("action"), **TINY)
    with pytest.raises(ValueError, match="unknown scoring"):
        PEDM(scoring="entropy")
    with pytest.raises(ValueError, match="members"):
        PEDM(members=0)


def test_score_wrong_dims_and_unfitted(fitted_pedm, pendulum_data):
    td = pendulum_data.clone()
    td["action"] = torch.zeros(*td.batch_size, 3)
    with pytest.raises(ValueError, match="action dim 1.*action dim 3"):
        fitted_pedm.score(td)
    with pytest.raises(NotFittedError):
        PEDM().score(pendulum_data)


def test_custom_keys(pendulum_data):
    td = TensorDict({"s": pendulum_data["observation"], "a": pendulum_data["action"],
                     "next": {"s": pendulum_data["next", "observation"]}}, pendulum_data.batch_size)
    det = PEDM.fit(td, observation_key="s", action_key="a", next_observation_key=("next", "s"), **TINY)
    assert det.score(td).shape == td.batch_size
    assert ("next", "ood_score") in det(td.clone()).keys(True)


def test_save_load_round_trip(fitted_pedm, pendulum_data, tmp_path):
    path = tmp_path / "pedm.safetensors"
    fitted_pedm.save(path)
    for loader in (PEDM.load, OODDetector.load):
        loaded = loader(path)
        assert isinstance(loaded, PEDM) and loaded.threshold_ == fitted_pedm.threshold_
        assert loaded.get_params() == fitted_pedm.get_params()
        torch.testing.assert_close(loaded.score(pendulum_data), fitted_pedm.score(pendulum_data), rtol=0, atol=0)


def test_corrupted_checkpoints_are_refused(fitted_pedm, tmp_path):
    path = tmp_path / "pedm.safetensors"
    fitted_pedm.save(path)
    blob = path.read_bytes()
    (tmp_path / "truncated").write_bytes(blob[: len(blob) // 2])
    flipped = bytearray(blob)
    flipped[-3] ^= 0x10
    (tmp_path / "flipped").write_bytes(bytes(flipped))

    class Payload:
        def __reduce__(self):
            return (exec, ("open(%r, 'w').write('pwned')" % str(tmp_path / "pwned"),))

    (tmp_path / "pickle").write_bytes(pickle.dumps(Payload()))
    for name, match in (("truncated", "truncated or corrupted"), ("flipped", "checksum"), ("pickle", "safetensors")):
        with pytest.raises(CheckpointError, match=match):
            PEDM.load(tmp_path / name)
    assert not (tmp_path / "pwned").exists()
    with pytest.raises(CheckpointError, match="no such"):
        PEDM.load(tmp_path / "missing")


def test_episode_ids_from_rows_done_and_collector():
    td = TensorDict({"next": {"done": torch.tensor([[0, 1, 0, 0], [0, 0, 0, 1]]).bool().unsqueeze(-1)}}, [2, 4])
    assert episode_ids(td).tolist() == [[0, 0, 1, 1], [2, 2, 2, 2]]
    flat = TensorDict({"collector": {"traj_ids": torch.tensor([5, 5, 6])}}, [3])
    assert episode_ids(flat).tolist() == [5, 5, 6]


def test_read_transitions_shape_errors():
    td = TensorDict({"observation": torch.zeros(5, 3), "action": torch.zeros(5, 1),
                     "next": {"observation": torch.zeros(5, 2)}}, [5])
    with pytest.raises(ValueError, match="shapes differ"):
        read_transitions(td, TransitionKeys())
    with pytest.raises(TypeError, match="TensorDict"):
        read_transitions({"observation": 1}, TransitionKeys())
