"""Domain randomisation (``train-policy --randomise``): per-episode draws from the stated ranges, clean resets,
replay from a seed, and the trainer option."""
import numpy as np
import pytest
import torch

from torchrl_ood.apps.train_policy import _cmd_train, _randomised_scenarios, register_cli
from torchrl_ood.envs import make_env
from torchrl_ood.envs.randomisation import HELD_OUT, MAGNITUDES, make_randomised_env, randomisation
from torchrl_ood.envs.scenarios import SEMANTIC_SCENARIOS
from torchrl_ood.trainers.config import TD3Config
from torchrl_ood.transforms import MagnitudeRange, mujoco_physics

torch.set_num_threads(1)


def _draws(env, episodes):
    out = []
    for _ in range(episodes):
        env.reset()
        out.append(dict(env.base_env.transform.magnitudes))
    return out


def test_every_episode_draws_from_the_stated_ranges_outside_the_held_out_band():
    """Each reset draws new magnitudes, inside MAGNITUDES and never in the held-out band, and sets them.

    Catches: drawing once per env instead of per episode (all draws equal); ignoring the held-out band (60 draws
    per scenario hit a 13 %-wide band with probability > 0.999); a parameter not set to its drawn value.
    """
    env = make_randomised_env("cartpole", probability=1.0, seed=0)
    model, _ = mujoco_physics(env)
    nominal_mass = model.body_mass.copy()
    params = {p.name: p for p in env.base_env.transform.parameters}
    draws = []
    for _ in range(60):
        env.reset()
        m = dict(env.base_env.transform.magnitudes)
        draws.append(m)
        np.testing.assert_allclose(model.body_mass, nominal_mass * (1 + 0.5 * m["body_mass"]), rtol=1e-12)
        assert float(params["action_offset"].transform.offset) == pytest.approx(0.2 * m["action_offset"], abs=1e-6)
        assert float(params["action_noise"].transform.std) == pytest.approx(0.2 * m["action_noise"], abs=1e-6)
        assert params["force"].transform.force[0] == pytest.approx(-10.0 * m["force"])
    for name in SEMANTIC_SCENARIOS:
        low, high = MAGNITUDES[name]
        values = [d[name] for d in draws]
        assert len(set(values)) == len(values), name
        assert all(low <= v <= high for v in values), name
        assert not any(HELD_OUT[0] < abs(v) < HELD_OUT[1] for v in values), name


def test_sensor_faults_are_scaled_per_episode_by_their_drawn_magnitude():
    """Sensor scenarios on request: each episode draws m outside the held-out band (shutdown never beyond 0.85, a
    dead sensor stays out of training) and the observation reads the severe fault scaled by m: the shut dims
    (1 - m) x, the others x, against a nominal twin env stepped with the same actions. Catches: the drawn m not
    reaching the transform (mutation seen to fail it: the magnitude setter not writing the schedule's)."""
    env = make_randomised_env("cartpole", ["sensor_shutdown", "sensor_noise"], probability=1.0, seed=4)
    transform = env.base_env.transform
    shutdown = next(p.transform for p in transform.parameters if p.name == "sensor_shutdown")
    ms = []
    noise = next(p for p in transform.parameters if p.name == "sensor_noise")
    for episode in range(6):
        env.set_seed(10 + episode)
        twin = make_env("cartpole", seed=10 + episode)
        td, twin_td = env.reset(), twin.reset()
        m = dict(transform.magnitudes)
        ms.append(m)
        assert shutdown.magnitude == m["sensor_shutdown"] and 0.0 <= m["sensor_shutdown"] <= HELD_OUT[0]
        noise.apply(0.0)  # the noise off for this step, so that the shutdown alone is compared
        action = torch.zeros(1)
        seen = env.step(td.set("action", action))["next", "observation"]
        true = twin.step(twin_td.set("action", action))["next", "observation"]
        dead = shutdown.affected_dims
        torch.testing.assert_close(seen[dead], (1 - m["sensor_shutdown"]) * true[dead])
        torch.testing.assert_close(seen[~dead], true[~dead])
    assert len({d["sensor_shutdown"] for d in ms}) == 6
    with pytest.raises(ValueError, match="magnitude must be a finite number >= 0"):  # the schedule's own check
        shutdown.magnitude = -0.1
    assert all(not HELD_OUT[0] < d["sensor_noise"] < HELD_OUT[1] and d["sensor_noise"] <= 1.5 for d in ms)


def test_probability_leaves_scenarios_nominal_in_some_episodes():
    """With probability 0.5 about half of the draws are exactly 0 (nominal). Catches: the probability ignored."""
    draws = _draws(make_randomised_env("cartpole", ["action_offset"], probability=0.5, seed=1), 40)
    zeros = sum(d["action_offset"] == 0.0 for d in draws)
    assert 8 <= zeros <= 32


def test_reset_restores_the_nominal_physics_before_the_next_draw():
    """A perturbed episode followed by an unperturbed one runs the nominal physics, and the reset state equals a
    nominal env's. Catches: the mass factor compounding over episodes (restore skipped), a force left applied."""
    env = make_randomised_env("cartpole", ["body_mass", "force"], probability=1.0, seed=2)
    model, data = mujoco_physics(env)
    nominal_mass = model.body_mass.copy()
    env.rollout(20)
    assert not np.allclose(model.body_mass, nominal_mass)
    transform = env.base_env.transform
    transform.probability = 0.0  # the next episode draws m = 0 everywhere
    td = env.reset()
    assert transform.magnitudes == {"body_mass": 0.0, "force": 0.0}
    np.testing.assert_array_equal(model.body_mass, nominal_mass)
    env.rollout(3)
    assert not data.xfrc_applied.any()
    ref = make_env("cartpole", seed=5)
    env.set_seed(5)
    torch.testing.assert_close(env.reset()["observation"], ref.reset()["observation"])
    assert td["observation"].shape == (4,)


def test_a_seed_replays_the_draws():
    """Same seed, same draws; another seed, others. Catches: draws from an unseeded generator."""
    a, b, c = (_draws(make_randomised_env("dm-cartpole", seed=s), 5) for s in (3, 3, 4))
    assert a == b and a != c


def test_bad_scenarios_and_ranges_fail_clearly():
    with pytest.raises(ValueError, match="only the suite's semantic and sensor scenarios"):
        randomisation("cartpole", ["wind"])
    with pytest.raises(ValueError, match="valid scenarios"):  # dm-cartpole has no sensor benchmark
        randomisation("dm-cartpole", ["sensor_noise"])
    with pytest.raises(ValueError, match="valid scenarios"):
        randomisation("walker2d", ["force"])
    with pytest.raises(ValueError, match="covers all"):
        MagnitudeRange(0.9, 1.1, held_out=(0.85, 1.15))
    with pytest.raises(ValueError, match="randomise: unknown scenarios"):
        TD3Config(randomise=("wind",)).validate()
    with pytest.raises(ValueError, match="randomise_probability"):
        TD3Config(randomise_probability=0.0).validate()


def test_trainer_option_round_trips_and_builds_the_randomised_env():
    """``--randomise`` alone selects the five semantic scenarios; the config round-trips through its dict and
    builds the randomised env. Catches: the option not reaching the env factory, lost in config.json."""
    import argparse

    parser = argparse.ArgumentParser()
    register_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["train-policy", "--task", "cartpole", "--randomise"])
    assert _randomised_scenarios(args.randomise) == SEMANTIC_SCENARIOS
    assert _randomised_scenarios(None) is None
    cfg = TD3Config.for_task("cartpole", randomise=_randomised_scenarios(args.randomise))
    assert TD3Config.from_dict(cfg.to_dict()) == cfg
    assert type(cfg.make_env(seed=0).base_env.transform).__name__ == "DomainRandomisation"
    assert "ood_label" not in TD3Config.for_task("cartpole").make_env(seed=0).observation_spec.keys()


def test_train_policy_randomise_runs_and_resumes(tmp_path):
    """A tiny ``train-policy --randomise`` run writes its config with the scenarios and resumes from its
    checkpoint. Catches: the CLI flag (or ``--actor-lr``) dropped, a resume that loses the randomisation."""
    import argparse
    import json

    parser = argparse.ArgumentParser()
    register_cli(parser.add_subparsers(dest="command"))
    base = ["train-policy", "--task", "cartpole", "--randomise", "force", "action_noise", "--hidden", "8",
            "--logger", "none", "--no-progress", "--out", str(tmp_path)]
    args = parser.parse_args(base + ["--frames", "1100", "--actor-lr", "3e-5"])
    assert _cmd_train(args) == 0
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["randomise"] == ["force", "action_noise"] and saved["randomise_probability"] == 0.5
    assert saved["actor_lr"] == 3e-5  # --actor-lr reaches the config
    args = parser.parse_args(base[:3] + base[6:] + ["--frames", "1200", "--resume"])  # no --randomise
    assert _cmd_train(args) == 0
    assert json.loads((tmp_path / "config.json").read_text())["randomise"] == ["force", "action_noise"]
    assert json.loads((tmp_path / "result.json").read_text())["frames"] == 1200
