"""The AR-noise scenarios of the suite and the bench-dexter helpers (threshold rule, rendering, one small run)."""
import pytest
import torch

from torchrl_ood.apps import bench_dexter
from torchrl_ood.envs import get_ar_scenario
from torchrl_ood.envs.scenarios import _CHEETAH_STD
from torchrl_ood.transforms import ARObservationNoise, ARStateNoise

torch.set_num_threads(1)


def test_ar_scenarios_follow_dexters_code():
    """Strengths x per-dimension scales and the sign of phi per task. Catches a lost reordering of CartPole's scales
    to InvertedPendulum's (x, theta, x_dot, theta_dot) and Reacher's phi sign (DEXTER's continuous env: -0.95)."""
    arno = get_ar_scenario("cartpole", "arno", "lag1", "light")
    assert arno.coefficients == (0.95,) and arno.scale == pytest.approx((1.5 * 0.25 * 0.75, 1.5 * 0.25 * 0.25,
                                                                         1.5 * 0.25 * 0.5, 1.5 * 0.25 * 0.4))
    arns = get_ar_scenario("cartpole", "arns", "lag2", "strong")
    assert arns.coefficients == (0.0, 0.95)
    assert arns.scale == pytest.approx(tuple(17.5 * 0.025 * v for v in (0.25, 0.06, 0.45, 0.5)))
    assert get_ar_scenario("reacher", "arno", "lag1", "medium").coefficients == (-0.95,)
    assert get_ar_scenario("reacher", "arns", "lag1", "light").scale == (0.1, 0.1, 0.0, 0.0)  # joints, not target
    assert isinstance(get_ar_scenario("cartpole", "arts", "lag1").build(), ARObservationNoise)
    assert isinstance(arns.build(), ARStateNoise)


def test_halfcheetah_strengths_are_reachers_times_the_nominal_std():
    arno = get_ar_scenario("halfcheetah", "arno", "lag1", "strong")
    assert arno.scale == pytest.approx(tuple(2.0 * s for s in _CHEETAH_STD))
    arns = get_ar_scenario("halfcheetah", "arns", "lag1", "light")
    assert len(arns.scale) == 9 and arns.scale[0] == 0.0  # qpos: rootx (unobserved) untouched
    assert arns.scale[1:] == pytest.approx(tuple(0.1 * s for s in _CHEETAH_STD[:8]))


def test_unknown_ar_scenarios_are_clear_errors():
    with pytest.raises(ValueError, match="no AR-noise scenarios for task 'pusher'"):
        get_ar_scenario("pusher", "arno", "lag1")
    with pytest.raises(ValueError, match="unknown mode 'arts' for reacher; valid: arno, arns"):
        get_ar_scenario("reacher", "arts", "lag1")
    with pytest.raises(ValueError, match="unknown strength"):
        get_ar_scenario("reacher", "arno", "lag1", "severe")


def test_episode_threshold_is_the_conformal_rank():
    """At most 5 % of new nominal episodes exceed it: with 40 maxima, the 39th smallest. Catches a plain quantile
    (which for n = 20 lies below the maximum and lets 5 % of the *calibration* episodes through)."""
    assert bench_dexter.episode_threshold(torch.arange(40.0)) == 38.0
    assert bench_dexter.episode_threshold(torch.arange(20.0)) == 19.0


def test_render_lists_every_detector_and_condition():
    rows = [{"task": "reacher", "group": "arno-light", "condition": c, "detector": d, "cost_ms": 0.1, "auroc": 0.4,
             "auroc_dexter": 0.6, "detected": 0.5, "median_delay": 3.0, "false_alarm": 0.0, "episodes": 2,
             "perturbed": 2} for c in ("arno-lag1-light", "arno-lag2-light") for d in ("PEDM", "DEXTER")]
    data = {"command": "cmd", "machine": "m", "date": "d", "seeds": [0], "rows": rows,
            "config": {"episodes": {"default": [1, 1, 1, 1]}, "features": "catch22", "pedm": {}}}
    text = bench_dexter.render(data)
    assert "| arno-lag2-light | 0.40 (0.60) / 0.50 / 3 | 0.40 (0.60) / 0.50 / 3 |" in text
    assert "| condition | PEDM | DEXTER |" in text


@pytest.mark.slow
def test_one_small_group_runs_and_resumes(tmp_path):
    config = {"episodes": {"default": [2, 5, 19, 2]}, "seed": 0, "features": "catch22", "pedm": {"max_epochs": 1}}
    run = bench_dexter._Run(tmp_path, config)
    rows = bench_dexter.run_group(run, "reacher", "arns-light")
    assert {r["detector"] for r in rows} == set(bench_dexter.DETECTORS) and len(rows) == 2 * len(bench_dexter.DETECTORS)
    assert bench_dexter.run_group(run, "reacher", "arns-light") == rows  # cached
    recosted = bench_dexter.recost_group(run, "reacher", "arns-light")
    assert [{**r, "cost_ms": 0} for r in recosted] == [{**r, "cost_ms": 0} for r in rows]  # only the costs change
    assert all(0 < r["cost_ms"] < 1e3 for r in recosted)
    assert bench_dexter.run_group(run, "reacher", "arns-light") == recosted  # the cache holds the new costs


def test_step_cost_is_the_step_scorers_cpu_time():
    """Catches: the cost timed on ``score_step`` (the checked path OODTransform does not run per step) or by the
    wall clock (a run paused or preempted by another job reads as a costly detector: 1819 ms once)."""
    import time
    from tensordict import TensorDict

    class Sleeper:
        def step_scorer(self, batch):
            assert batch == torch.Size([])
            return lambda o, a, n, state: (time.sleep(0.01), state)

        def init_state(self, batch):
            return None

        def score_step(self, *args):
            raise AssertionError("the cost must time the step scorer")

    episode = TensorDict({"observation": torch.zeros(5, 3), "action": torch.zeros(5, 1),
                          "next": {"observation": torch.zeros(5, 3)}}, [5])
    assert bench_dexter.step_cost_ms(Sleeper(), episode) < 5.0  # 10 ms asleep per step, no CPU


def test_episode_cache_uses_the_package_file_format_and_never_unpickles(tmp_path, monkeypatch):
    """Catches: the run cache written with torch.save and read with torch.load(weights_only=False), the one
    loader of the package that would run a pickle payload."""
    from tensordict import TensorDict

    episodes = TensorDict({"observation": torch.randn(2, 5, 3), "action": torch.randn(2, 5, 1),
                           "next": {"observation": torch.randn(2, 5, 3),
                                    "done": torch.zeros(2, 5, 1, dtype=torch.bool)}}, [2, 5])
    monkeypatch.setattr(bench_dexter, "_env", lambda *args: None)
    monkeypatch.setattr(bench_dexter, "load_policy", lambda *args, **kwargs: None)
    monkeypatch.setattr(bench_dexter, "collect_episodes", lambda *args: episodes.clone())
    run = bench_dexter._Run(tmp_path, {})
    first = run.episodes("reacher", "clean", "fit", None, 2, 0)

    def refuse(*args, **kwargs):
        raise AssertionError("the cache must not be collected again or read with torch.load")
    monkeypatch.setattr(bench_dexter, "collect_episodes", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    cached = run.episodes("reacher", "clean", "fit", None, 2, 0)
    assert (tmp_path / "episodes" / "reacher" / "clean" / "fit.safetensors").is_file()
    assert cached.batch_size == first.batch_size and (cached == first).all()


def test_recost_and_tsfresh_together_are_a_clear_error(tmp_path):
    """Catches: ``--recost --tsfresh K`` silently re-measuring the rows and skipping the tsfresh check."""
    from torchrl_ood.cli import main

    with pytest.raises(SystemExit, match="--recost re-measures"):
        main(["bench-dexter", "--out", str(tmp_path), "--recost", "--tsfresh", "1", "--tasks", "reacher"])
