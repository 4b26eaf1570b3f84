"""OODEvalHook: logs its values during short training runs (hand-written loop and torchrl Trainer)."""
import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.record.loggers import CSVLogger
from torchrl.trainers import Trainer

from torchrl_ood.envs import make_env
from torchrl_ood.hooks import OODEvalHook, pedm_refitter

NOMINAL_KEYS = {"ood/nominal/false_alarm_rate", "ood/nominal/fallback_rate", "ood/nominal/return"}
FORCE_KEYS = {"ood/force/auroc", "ood/force/flag_rate", "ood/force/fallback_rate", "ood/force/return"}


def tiny_actor():
    torch.manual_seed(0)
    return TensorDictModule(nn.Sequential(nn.Linear(4, 1), nn.Tanh()), in_keys=["observation"], out_keys=["action"])


def logged(log_dir) -> dict[str, list[tuple[int, float]]]:
    """name -> [(step, value)] from a CSVLogger directory."""
    out = {}
    for path in Path(log_dir).rglob("scalars/**/*.csv"):
        name = str(path.relative_to(next(Path(log_dir).rglob("scalars")))).removesuffix(".csv")
        rows = [line.split(",") for line in path.read_text().splitlines() if line]
        out[name] = [(int(float(s)), float(v)) for s, v in rows]
    return out


def test_hook_logs_in_a_hand_written_loop(fitted_pedm, tmp_path):
    actor = tiny_actor()
    hook = OODEvalHook("cartpole", fitted_pedm, every_n_frames=100, scenarios=["force"], episodes=1, injection=3,
                       fallback="neutral", mode="immediate", logger=CSVLogger("loop", str(tmp_path)))
    collector = Collector(make_env("cartpole", seed=0), actor, frames_per_batch=50, total_frames=250)
    frames, results = 0, []
    for batch in collector:  # a plain training loop would update `actor` here
        frames += batch.numel()
        results.append(hook(frames, actor))
    collector.shutdown()
    assert [r is not None for r in results] == [False, True, False, True, False]
    logs = logged(tmp_path)
    assert NOMINAL_KEYS | FORCE_KEYS | {"ood/auroc_mean"} <= set(logs)
    assert [step for step, _ in logs["ood/force/auroc"]] == [100, 200]
    for key in (NOMINAL_KEYS | FORCE_KEYS) - {"ood/nominal/return", "ood/force/return"}:
        assert all(0.0 <= v <= 1.0 for _, v in logs[key]), key
    assert hook.history[-1]["ood/force/return"] > 0


def test_hook_registered_on_a_torchrl_trainer_logs_through_its_logger(tmp_path):
    actor = tiny_actor()

    class Loss(TensorDictModuleBase):
        in_keys, out_keys = ["observation"], ["loss_actor"]

        def __init__(self):
            super().__init__()
            self.actor = actor

        def forward(self, td):
            return TensorDict(loss_actor=self.actor(td.copy())["action"].pow(2).mean())

    collector = Collector(make_env("cartpole", seed=0), actor, frames_per_batch=50, total_frames=200)
    trainer = Trainer(collector=collector, total_frames=200, frame_skip=1, optim_steps_per_batch=1, loss_module=Loss(),
                      optimizer=torch.optim.Adam(actor.parameters(), 1e-3), logger=CSVLogger("trainer", str(tmp_path)),
                      progress_bar=False)
    detector = pedm_refitter("cartpole", max_epochs=2, hidden=(16,), particles=20)  # refitted on the current policy
    hook = OODEvalHook("cartpole", detector, every_n_frames=100, scenarios=["force"], episodes=1, injection=3,
                       fit_episodes=3).register(trainer)
    trainer.train()
    logs = logged(tmp_path)
    assert NOMINAL_KEYS | FORCE_KEYS <= set(logs)
    assert [step for step, _ in logs["ood/nominal/false_alarm_rate"]] == [100, 200]
    assert [h["step"] for h in hook.history] == [100, 200]
    assert not math.isnan(hook.history[0]["ood/force/auroc"])


def test_bad_hook_arguments():
    with pytest.raises(TypeError, match="detector"):
        OODEvalHook("cartpole")
    with pytest.raises(TypeError, match="exactly one"):
        OODEvalHook(detector=lambda data: None)
    hook = OODEvalHook("cartpole", lambda data: None, every_n_frames=10, scenarios=[])
    with pytest.raises(TypeError, match="no policy"):
        hook(10)


def test_td3_trainer_turns_the_hook_on_with_one_option(tmp_path, monkeypatch):
    import torchrl_ood.hooks as hooks
    from torchrl_ood.trainers import TD3Config, train

    tiny = hooks.pedm_refitter
    monkeypatch.setattr(hooks, "pedm_refitter", lambda task: tiny(task, max_epochs=2, hidden=(16,), particles=20))
    cfg = TD3Config.for_task("cartpole", total_frames=200, init_random_frames=50, frames_per_batch=50, batch_size=16,
                             hidden_sizes=(8,), eval_every=200, eval_episodes=1, checkpoint_every=200,
                             buffer_size=1000, logger="csv", progress=False, out_dir=str(tmp_path),
                             ood_eval_every=100)
    train(cfg)
    logs = logged(tmp_path / "logs")
    assert NOMINAL_KEYS <= set(logs) and "ood/force/auroc" in logs and "ood/sensor_noise/fallback_rate" in logs
    assert [step for step, _ in logs["ood/nominal/fallback_rate"]] == [100, 200]
    assert TD3Config().ood_eval_every == 0  # off by default
