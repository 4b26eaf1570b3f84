"""The shared detector training (``torchrl_ood.detectors.training``): fits score exactly as the per-detector
loops they replaced, early stopping keeps each member's best weights, and ``.to(device)`` before ``fit`` holds."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_ood import PEDM, LSTMDetector, RIQNDetector
from torchrl_ood.detectors.training import EarlyStopping, guarded_std, train_epochs


def _data(seed, episodes=8, steps=40):
    """A damped two-dimensional system driven by the action, plus a constant column (its std is guarded to 1)."""
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(episodes, steps, 1, generator=g) * 2 - 1
    s = torch.zeros(episodes, steps + 1, 3)
    s[:, 0, :2] = torch.randn(episodes, 2, generator=g)
    s[:, :, 2] = 0.5
    for t in range(steps):
        s[:, t + 1, 0] = 0.9 * s[:, t, 0] + 0.1 * s[:, t, 1]
        s[:, t + 1, 1] = 0.9 * s[:, t, 1] + 0.3 * a[:, t, 0] + 0.05 * torch.randn(episodes, generator=g)
    return TensorDict({"observation": s[:, :-1], "action": a, "next": {"observation": s[:, 1:]}}, [episodes, steps])


def _detectors():
    return {
        "pedm": PEDM(members=2, hidden=(8,), learning_rate=0.03, max_epochs=60, patience=2, particles=5,
                     batch_size=64, seed=3, progress=False),
        "lstm": LSTMDetector(num_layers=2, hidden_size=8, head_size=8, max_epochs=40, patience=2, bptt_steps=15,
                             batch_episodes=3, seed=1, progress=False),
        "riqn": RIQNDetector(hidden_size=8, n_cos=8, learning_rate=0.03, max_epochs=20, patience=1, batch_episodes=3,
                             bptt_steps=15, seed=2, progress=False),
    }


# Printed by the per-detector training loops this module replaced (commit a05f302, on the project's machine of the
# time), on the same data and seeds: epochs run (all three stopped early), best validation loss, and the scores of
# the 20 test transitions.
_BEFORE = {
    "pedm": (6, [0.07445739209651947, 0.05779387429356575],
             [0.0489085, 0.0114323, 0.0961974, 0.0625604, 0.0849545, 0.054535, 0.0160396, 0.0411671, 0.0694877,
              0.0110177, 0.0416256, 0.0744757, 0.0508958, 0.1552817, 0.1099952, 19.5821323, 0.1284617, 0.0141981,
              0.0119132, 0.1103685]),
    "lstm": (7, 0.4348815381526947,
             [1.3072547, 1.3626127, 0.7561638, 1.3517295, 1.1476619, 0.6506237, 0.4613905, 0.5956974, 0.5115272,
              0.4021152, 0.6719213, 0.1391962, 0.3285589, 0.2281547, 0.0349012, 25.8674068, 0.5385929, 0.0154183,
              1.0396587, 0.1818074]),
    "riqn": (6, 0.0522652268409729,
             [0.7014106, 0.4154525, 0.3554014, 0.8520572, 0.4307895, 0.6105884, 0.3966774, 0.556172, 0.3906612,
              0.3676351, 0.3968247, 0.3024103, 0.412195, 0.4116406, 0.3395104, 3.9521723, 0.5494531, 0.3145026,
              0.7128842, 0.3303269]),
}

# Float training is not bit-identical across CPUs. Largest relative deviation from _BEFORE measured on an AMD EPYC
# (torch 2.15.0): PEDM and LSTM 3.5e-6 (scores), RIQN 1.8e-4 (validation loss) and 7.8e-4 (scores; its quantile
# loss amplifies rounding over six epochs). Tolerances are about ten times that.
_RTOL = {"pedm": 5e-5, "lstm": 5e-5, "riqn": 5e-3}


@pytest.mark.parametrize("name", list(_BEFORE))
def test_fits_score_as_the_loops_they_replaced(name):
    """Same seeds, same epochs, same best validation loss, same scores (within the cross-machine rounding of
    ``_RTOL``) as before the move.

    Mutations caught (each checked): not restoring the best weights, stopping one epoch later (patience off by
    one), an unguarded std (the constant column).
    """
    test = _data(1, episodes=2, steps=10)
    test["next", "observation"][1, 5:] += 0.5
    detector = _detectors()[name].fit(_data(0))
    epochs, best, scores = _BEFORE[name]
    assert len(detector.history_) == epochs
    selected = detector.validation_mse_ if name == "pedm" else detector.validation_loss_
    rtol = _RTOL[name]
    torch.testing.assert_close(torch.tensor(selected), torch.tensor(best), rtol=rtol, atol=1e-7)
    torch.testing.assert_close(detector.score(test).reshape(-1), torch.tensor(scores), rtol=rtol, atol=1e-6)


def test_early_stopping_keeps_each_members_best_weights():
    """Per-member losses: member 0 is best at epoch 0, member 1 at epoch 1; ``restore`` puts back each member's
    own best slice. Mutation caught: copying all members' weights whenever any member improved."""
    net = torch.nn.Module()
    net.weight = torch.nn.Parameter(torch.zeros(2, 1))  # dimension 0 = members
    stop = EarlyStopping(net, patience=2)
    for value, loss in ((1.0, [1.0, 1.0]), (2.0, [1.5, 0.5]), (3.0, [1.2, 0.6]), (4.0, [1.1, 0.7])):
        net.weight.data.fill_(value)
        stopped = stop.step(torch.tensor(loss))
    assert stopped and stop.best == [1.0, 0.5]
    stop.restore()
    assert net.weight.data.reshape(-1).tolist() == [1.0, 2.0]


def test_improvement_threshold_and_guarded_std():
    """A gain below the relative threshold is no improvement (mutation caught: ``loss < best``); constant columns
    and a single row get unit scale (mutation caught: dividing by a zero std)."""
    stop = EarlyStopping(torch.nn.Linear(1, 1), patience=1, min_improvement=1e-2)
    assert not stop.step(1.0) and stop.step(0.995) and stop.best == 1.0
    assert guarded_std(torch.tensor([[1.0, 2.0], [1.0, 4.0]])).tolist() == [1.0, torch.tensor(2.0).sqrt().item()]
    assert guarded_std(torch.tensor([[3.0, 5.0]])).tolist() == [1.0, 1.0]


def test_train_epochs_restores_the_best_epoch():
    """The module ends with the weights of its best validation epoch, not its last one. Mutation caught: deleting
    the ``restore`` (the regression issue 16 found in ``test_best_validation_weights_restored``)."""
    net = torch.nn.Linear(1, 1, bias=False)
    losses = iter([3.0, 1.0, 2.0, 2.5])

    def epoch(i):
        net.weight.data.fill_(float(i))
        return 0.0

    history, best = train_epochs(net, epoch, lambda: next(losses), max_epochs=10, patience=2, progress=False)
    assert len(history) == 4 and best == 1.0 and net.weight.item() == 1.0


class _Seen(Exception):
    pass


@pytest.mark.parametrize("name", ["pedm", "lstm"])
def test_to_device_before_fit_is_kept(name, monkeypatch):
    """``detector.to(device)`` before ``fit`` is where fit trains (it used to rebuild the model on the CPU). Checked
    without a GPU on the meta device: the optimizer gets the model's weights there. Mutation caught: not moving
    the freshly built model (``self.to(device)`` in ``_fit``)."""
    seen = []

    def spy(params, *args, **kwargs):
        seen.extend(p.device for p in params)
        raise _Seen

    monkeypatch.setattr(torch.optim, "Adam", spy)
    detector = _detectors()[name].to("meta")
    assert detector.device == torch.device("meta")
    with pytest.raises(_Seen):
        detector.fit(_data(0))
    assert seen and set(seen) == {torch.device("meta")}


def test_to_other_dtype_before_fit_is_refused():
    """Detectors train and score in float32: a dtype conversion before fit is a clear error, not silently undone."""
    with pytest.raises(ValueError, match="float32.*torch.float64"):
        _detectors()["pedm"].to(torch.float64).fit(_data(0))
