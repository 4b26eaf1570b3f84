"""Recurrent baselines (LSTM, LSTM+, RIQN): per-sub-env hidden state online, reset with the episode, == offline."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymEnv, SerialEnv, TransformedEnv

from conftest import pendulum_rollouts
from torchrl_ood import BASELINES, LSTMDetector, OODTransform, RIQNDetector

TINY = {
    "LSTM": dict(num_layers=2, hidden_size=16, max_epochs=4),
    "LSTM+": dict(num_layers=2, hidden_size=16, max_epochs=4),
    "RIQN": dict(hidden_size=16, n_cos=16, max_epochs=4),
}


def make_env():
    return GymEnv("InvertedPendulum-v5")


@pytest.fixture(scope="module")
def fitted(pendulum_data):
    held_out = pendulum_rollouts(2, seed=1)
    return {name: BASELINES[name](**kw).fit(pendulum_data).calibrate(held_out) for name, kw in TINY.items()}


def has_partial_reset(td):
    done = td["next", "done"].squeeze(-1)  # [2, T]
    return bool((done[0] != done[1]).any())


@pytest.mark.parametrize("name", list(TINY))
@pytest.mark.parametrize("layout", ["transformed_serial", "serial_of_transformed"])
def test_batched_env_with_partial_resets(fitted, name, layout):
    det = fitted[name]
    if layout == "transformed_serial":
        env = TransformedEnv(SerialEnv(2, make_env), OODTransform(det))
    else:
        env = SerialEnv(2, lambda: TransformedEnv(make_env(), OODTransform(det)))
    env.set_seed(5)
    td = env.rollout(50, break_when_any_done=False)
    assert td.batch_size == (2, 50) and has_partial_reset(td)
    torch.testing.assert_close(td["next", "ood_score"].squeeze(-1), det.score(td), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", list(TINY))
def test_history_matters_and_resets_clear_it(fitted, name, pendulum_data):
    det = fitted[name]
    episode = pendulum_data[0, :20]
    obs, act, nxt = episode["observation"], episode["action"], episode["next", "observation"]
    state = det.init_state(torch.Size([2]))
    for t in range(10):  # sub-env 0 sees the episode, sub-env 1 stays fresh (reset every step)
        x = lambda v: v[t].expand(2, -1)  # noqa: E731
        scores, state = det.score_step(x(obs), x(act), x(nxt), state)
        state = det.reset_state(state, torch.tensor([False, True]))
        if t == 0:
            assert scores[0] == scores[1]
    assert not torch.equal(state[0], state[1]) and not state[1].any()
    assert det.reset_state(state, None).abs().sum() == 0
    # An unbatched env: state without batch dims; a missing state means a fresh one.
    single = det.init_state(torch.Size([]))
    assert single.shape == det.init_state(torch.Size([3])).shape[1:]
    s1, single = det.score_step(obs[0], act[0], nxt[0], single)
    s2, _ = det.score_step(obs[0], act[0], nxt[0], None)
    assert s1.shape == () and s1 == s2 and single.shape == det.init_state(torch.Size([])).shape


@pytest.mark.parametrize("name", list(TINY))
def test_flat_interleaved_episodes_score_like_rows(fitted, name, pendulum_data):
    det = fitted[name]
    rows = pendulum_data[:2, :30].clone()
    rows["next", "done"].zero_()
    flat = torch.stack([rows[0], rows[1]], 1).reshape(-1)  # steps of two episodes interleaved
    flat["collector", "traj_ids"] = torch.tensor([7, 3]).repeat(30)
    by_rows = det.score(rows)
    torch.testing.assert_close(det.score(flat), torch.stack([by_rows[0], by_rows[1]], 1).reshape(-1))
    # time order is what matters: the same rows scored as one episode differ
    assert not torch.allclose(det.score(rows.reshape(-1)), by_rows.reshape(-1))


def test_non_finite_step_enters_as_zeros_online_and_offline(fitted, pendulum_data):
    det = fitted["LSTM+"]
    td = pendulum_data[0, :15].clone()
    td["next", "done"].zero_()
    td["action"][4, 0] = float("nan")
    offline = det.score(td)
    state, online = det.init_state(torch.Size([])), []
    for t in range(15):
        score, state = det.score_step(td["observation"][t], td["action"][t], td["next", "observation"][t], state)
        online.append(score)
    torch.testing.assert_close(torch.stack(online), offline, rtol=1e-5, atol=1e-5)
    assert torch.isinf(offline[4]) and torch.isfinite(offline[torch.arange(15) != 4]).all()


def test_fit_is_seeded_and_keeps_the_best_epoch(pendulum_data):
    kw = dict(num_layers=1, hidden_size=8, max_epochs=5, progress=False)
    a, b = LSTMDetector.fit(pendulum_data, seed=1, **kw), LSTMDetector.fit(pendulum_data, seed=1, **kw)
    assert torch.equal(a.score(pendulum_data), b.score(pendulum_data))
    assert a.validation_loss_ == min(h["val_loss"] for h in a.history_)
    stopped = RIQNDetector.fit(pendulum_data, hidden_size=8, n_cos=8, learning_rate=1e-12, max_epochs=50, patience=2,
                               progress=False)
    assert len(stopped.history_) == 3
    whole = LSTMDetector.fit(pendulum_data, seed=1, bptt_steps=None, **kw)
    assert not torch.equal(whole.score(pendulum_data), a.score(pendulum_data))
    with pytest.raises(ValueError, match="bptt_steps"):
        LSTMDetector(bptt_steps=0)


def test_explicit_validation_set(pendulum_data):
    det = LSTMDetector.fit(pendulum_data[:4], validation=pendulum_data[4:], num_layers=1, hidden_size=8, max_epochs=2,
                           progress=False)
    assert len(det.history_) == 2
    one_row = TensorDict({k: pendulum_data[0][k] for k in ("observation", "action")}, [60])
    one_row["next", "observation"] = pendulum_data[0]["next", "observation"]
    with pytest.raises(ValueError, match="at least 2 episodes"):
        LSTMDetector.fit(one_row, num_layers=1, max_epochs=1, progress=False)
