"""Fast tests of the TD3 trainer (smoke training, checkpoints, resume) and of the policy loader."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from torchrl_ood.checkpoint import CheckpointError
from torchrl_ood.envs import make_env
from torchrl_ood.trainers import TD3Config, load_policy
from torchrl_ood.trainers import td3 as td3_mod
from torchrl_ood.trainers.networks import build_actor
from torchrl_ood.trainers.evaluation import export_actor
from torchrl_ood.trainers.resume import load_checkpoint
from torchrl_ood.trainers.td3 import train


def _tiny(tmp_path, **kw):
    values = dict(total_frames=200, init_random_frames=50, frames_per_batch=50, batch_size=16, hidden_sizes=(8,),
                  eval_every=100, eval_episodes=1, checkpoint_every=100, buffer_size=1000, logger="csv",
                  progress=False, out_dir=str(tmp_path))
    values.update(kw)
    return TD3Config.for_task("cartpole", **values)


def test_smoke_train_writes_checkpoint_and_resumes(tmp_path):
    res = train(_tiny(tmp_path))
    assert (res.frames, res.updates, res.stopped) == (200, 200, "total_frames")
    assert (tmp_path / "config.json").is_file() and (tmp_path / "result.json").is_file()
    assert json.loads((tmp_path / "config.json").read_text())["hidden_sizes"] == [8]
    assert any((tmp_path / "logs").rglob("*.csv"))
    state = load_checkpoint(tmp_path / "checkpoint.safetensors")
    assert state["frames"] == 200 and state["updates"] == 200
    assert next(iter(state["buffer"].values())).shape[0] == 200

    res2 = train(_tiny(tmp_path, total_frames=300), resume=True)
    assert (res2.frames, res2.updates) == (300, 300)  # counters continue
    state = load_checkpoint(tmp_path / "checkpoint.safetensors")
    assert next(iter(state["buffer"].values())).shape[0] == 300  # replay contents restored, then extended
    assert [e["frames"] for e in res2.evals][:2] == [100, 200]  # eval history kept
    policy = load_policy("cartpole", path=res2.actor_path)
    assert make_env("cartpole", seed=0).rollout(5, policy, break_when_any_done=False)["action"].shape == (5, 1)


def test_crashed_run_resumes_from_last_checkpoint(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = td3_mod.evaluate

    def crashing(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:  # eval at frame 300: die after checkpoints at 100 and 200
            raise RuntimeError("simulated crash")
        return real(*a, **k)

    monkeypatch.setattr(td3_mod, "evaluate", crashing)
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(_tiny(tmp_path, total_frames=400))
    assert load_checkpoint(tmp_path / "checkpoint.safetensors")["frames"] == 200  # lost at most one interval
    monkeypatch.setattr(td3_mod, "evaluate", real)
    res = train(_tiny(tmp_path, total_frames=300), resume=True)
    assert res.frames == 300 and res.updates == 300


def test_max_minutes_stops_cleanly(tmp_path):
    res = train(_tiny(tmp_path, total_frames=10_000_000, max_minutes=0.05))
    assert res.stopped == "max_minutes" and res.frames < 10_000_000
    assert (tmp_path / "best_actor.safetensors").is_file()
    assert load_checkpoint(tmp_path / "checkpoint.safetensors")["frames"] == res.frames


def test_config_errors_and_task_defaults():
    with pytest.raises(ValueError, match="unknown TD3Config fields"):
        TD3Config.from_dict({"task": "cartpole", "lr": 1})
    with pytest.raises(ValueError, match="valid tasks"):
        TD3Config.for_task("nope")
    assert TD3Config.for_task("cartpole").init_random_frames == 1000


def test_corrupted_training_checkpoint(tmp_path):
    for name in ("checkpoint.safetensors", "checkpoint.pt"):
        p = tmp_path / name
        p.write_bytes(b"not a checkpoint")
        with pytest.raises(CheckpointError):
            load_checkpoint(p)


_LEGACY = Path(__file__).parent / "data" / "td3-legacy"


def _legacy_config(out, total_frames):
    values = json.loads((_LEGACY / "config.json").read_text())
    return TD3Config.from_dict({**values, "out_dir": str(out), "total_frames": total_frames})


def _close(evals, expected):
    assert [int(e["frames"]) for e in evals] == [int(e["frames"]) for e in expected]
    torch.testing.assert_close(torch.tensor([e["mean"] for e in evals], dtype=torch.float64),
                               torch.tensor([e["mean"] for e in expected], dtype=torch.float64), rtol=1e-5, atol=1e-4)


def test_same_seed_gives_the_evaluations_of_the_trainer_before_the_split(tmp_path):
    """A fresh Reacher run (300 frames, tiny nets) evaluates exactly as the one-function ``train`` of commit
    a05f302 did (``expected.json``, written by that code). Mutation caught (checked): dropping the policy delay;
    any change to the seeding, the construction order or the update schedule changes these returns."""
    expected = json.loads((_LEGACY / "expected.json").read_text())["fresh_300"]
    res = train(_legacy_config(tmp_path, 300))
    assert res.updates == expected["updates"]
    _close(res.evals, expected["evals"])


def test_legacy_checkpoint_resumes_as_before_then_is_replaced(tmp_path):
    """``tests/data/td3-legacy/checkpoint.pt`` was written by the torch.save trainer (commit a05f302, see its
    ``make_fixture.py``): resuming it continues exactly as that trainer did, and from then on the run is in the
    new format (the superseded ``checkpoint.pt`` is removed). Mutations caught: not restoring the optimizers, the
    replay buffer or the RNG of a legacy file (the evaluations differ); leaving ``checkpoint.pt`` behind."""
    shutil.copy(_LEGACY / "checkpoint.pt", tmp_path / "checkpoint.pt")
    expected = json.loads((_LEGACY / "expected.json").read_text())["resumed_to_300"]
    res = train(_legacy_config(tmp_path, 300), resume=True)
    assert (res.frames, res.updates) == (expected["frames"], expected["updates"])
    _close(res.evals, expected["evals"])
    assert not (tmp_path / "checkpoint.pt").exists()
    assert load_checkpoint(tmp_path / "checkpoint.safetensors")["frames"] == 300


def _export_cartpole(tmp_path):
    env = make_env("cartpole", seed=0)
    spec = env.action_spec.space
    actor = build_actor(4, 1, (16, 16), spec.low, spec.high)
    path = tmp_path / "actor.safetensors"
    export_actor(path, actor.state_dict(), TD3Config(task="cartpole", hidden_sizes=(16, 16)), 4, 1)
    return actor, path, env


def test_loader_round_trip(tmp_path):
    actor, path, env = _export_cartpole(tmp_path)
    loaded = load_policy(path=path, env=env)
    assert loaded.in_keys == ["observation"] and loaded.out_keys == ["action"]
    td = env.reset()
    assert torch.equal(loaded(td.clone())["action"], actor(td.clone())["action"])
    assert env.rollout(10, loaded, break_when_any_done=False)["action"].shape == (10, 1)


def test_loader_refuses_wrong_shapes_unknown_task_and_truncation(tmp_path):
    _, path, _ = _export_cartpole(tmp_path)
    with pytest.raises(ValueError, match="observation size 4 / action size 1"):
        load_policy("reacher", path=path)
    with pytest.raises(ValueError, match="observation size"):
        load_policy(path=path, env=make_env("pusher"))
    with pytest.raises(ValueError, match="unknown task 'cheetah'.*valid tasks: cartpole"):
        load_policy("cheetah")
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(CheckpointError):
        load_policy("cartpole", path=truncated)
    flipped = bytearray(path.read_bytes())
    flipped[-5] ^= 0xFF
    (tmp_path / "flipped.safetensors").write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match="checksum"):
        load_policy("cartpole", path=tmp_path / "flipped.safetensors")
    with pytest.raises(ValueError, match="needs a task name or a path"):
        load_policy()


def test_init_actor_fine_tunes_from_the_file_and_the_warmup_freezes_it(tmp_path):
    torch.manual_seed(123)
    actor, path, _ = _export_cartpole(tmp_path)
    cfg = _tiny(tmp_path / "run", hidden_sizes=(16, 16), init_actor=str(path), init_random_frames=0,
                critic_warmup_updates=10_000)
    run = td3_mod._build(cfg, 0)
    target = run.loss.target_actor_network_params.flatten_keys(".")
    for k, v in actor.state_dict().items():
        assert torch.equal(run.actor.state_dict()[k], v), k  # the actor starts from the file...
        if k.endswith(("weight", "bias")):
            assert torch.equal(target[k], v), k  # ...and so does its target
    res = train(cfg)
    assert res.updates > 0
    final = load_policy(path=tmp_path / "run" / "final_actor.safetensors", env=make_env("cartpole"))
    assert all(torch.equal(final.state_dict()[k], v) for k, v in actor.state_dict().items())  # frozen in warm-up

    moved = train(_tiny(tmp_path / "run2", hidden_sizes=(16, 16), init_actor=str(path), init_random_frames=0))
    final = load_policy(path=Path(moved.run_dir) / "final_actor.safetensors", env=make_env("cartpole"))
    assert not all(torch.equal(final.state_dict()[k], v) for k, v in actor.state_dict().items())


def test_init_actor_errors(tmp_path):
    _, path, _ = _export_cartpole(tmp_path)
    with pytest.raises(ValueError, match="neither a file nor a shipped policy"):
        td3_mod._build(_tiny(tmp_path, init_actor="no-such-policy"), 0)
    with pytest.raises(ValueError, match="hidden_sizes \\[8\\]"):
        td3_mod._build(_tiny(tmp_path, init_actor=str(path)), 0)
    with pytest.raises(ValueError, match="critic_warmup_updates must be >= 0"):
        _tiny(tmp_path, critic_warmup_updates=-1)


def test_handover_training_lets_the_primary_start_the_episodes(tmp_path):
    """Catches: hand-over episodes not started by the primary (its deterministic actions absent from the replay
    buffer before the take-over step), the learner never taking over, or a bad probability accepted."""
    cfg = _tiny(tmp_path, init_random_frames=0, handover_from="cartpole", handover_probability=1.0,
                total_frames=100)
    run = td3_mod._build(cfg, 0)
    primary = load_policy("cartpole", env=make_env("cartpole"))
    data = run.env.rollout(200, run.explore)  # one episode (it stops at the first done)
    takeover = run.explore.takeover_at  # drawn at the episode's first step
    assert 0 < takeover < data.shape[0], (takeover, data.shape)  # seed 0: a take-over within the episode
    with torch.no_grad():
        expected = primary(data[:takeover].select("observation").clone())["action"]
    assert torch.allclose(data[:takeover]["action"], expected)  # the primary, no exploration noise
    learner = data[takeover:]["action"]
    assert not torch.allclose(learner, primary(data[takeover:].select("observation").clone())["action"])
    assert train(cfg).frames == 100  # the collector runs the hand-over policy end to end
    with pytest.raises(ValueError, match="handover_probability must be in"):
        _tiny(tmp_path, handover_from="cartpole", handover_probability=0.0)
