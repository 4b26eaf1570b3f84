"""The soak benchmark as a smoke test (a few thousand steps; the real run is ``torchrl-ood soak``), and the memory
regression it is there to catch."""
import json

import torch
from tensordict import TensorDict

from torchrl_ood import OODDetector, OODTransform
from torchrl_ood.apps import soak
from torchrl_ood.apps.soak import SoakConfig, run_soak
from torchrl_ood.cli import main


def test_soak_smoke_reports_windows_and_a_verdict():
    cfg = SoakConfig(task="cartpole", steps=2000, envs=4, scenario="sensor_noise", fallback="hold", mode="hysteresis",
                     window=400, fit_episodes=3, fit_epochs=2, progress=False)
    report = run_soak(cfg)
    assert report["steps"] == 2000 and len(report["windows"]) == 5
    assert all(w["rss_mb"] > 0 and w["steps_per_s"] > 0 for w in report["windows"])
    assert report["episodes_ended"] > 0 and report["detector_errors"] == 0 and report["torch_threads"] == 1
    assert torch.get_num_threads() == 1  # closing the batched env does not leave torch on more threads
    assert set(report["verdict"]) >= {"memory_ok", "speed_ok", "passed", "rss_growth_mb", "speed_ratio"}


def test_soak_cli_exit_status_is_the_verdict(tmp_path, capsys):
    """The exit status is 0 when the verdict passes and 1 when it fails, and the report says the same. The verdict
    of a run this short is noise, so the tolerances decide it: unlimited (must pass) and impossible (the end speed
    would have to be 1001 times the start's: must fail).

    Mutation caught: ``soak._cli`` returning 0 (or 1) whatever the verdict, or the inverse of the verdict.
    """
    base = ["soak", "--steps", "400", "--envs", "2", "--window", "100", "--fit-episodes", "2", "--fit-epochs", "1",
            "--no-progress", "--rss-tolerance-mb", "1e9"]
    for speed_tolerance, expected_rc in (("1.0", 0), ("-1000", 1)):
        out = tmp_path / f"soak-{expected_rc}.json"
        rc = main([*base, "--speed-tolerance", speed_tolerance, "--out", str(out)])
        assert rc == expected_rc
        assert json.loads(out.read_text())["verdict"]["passed"] is (expected_rc == 0)
        printed = capsys.readouterr().out
        assert "monitored steps" in printed and printed.rstrip().endswith("PASS" if rc == 0 else "FAIL")


class _AlwaysFails(OODDetector):
    def _fit(self, train, validation):
        pass

    def _score(self, data):
        raise RuntimeError("broken model")


def test_regression_fail_safe_errors_do_not_grow_without_bound(pendulum_data):
    """Bug found for the soak: every fail-safe step appended to OODTransform.errors, so a detector failing on
    every step of a 1e6-step run grew a million-entry list."""
    transform = OODTransform(_AlwaysFails().fit(pendulum_data), threshold=0.0)
    transform._reset(None, TensorDict({"observation": torch.zeros(2, 4)}, [2]))
    root = TensorDict({"observation": torch.zeros(2, 4), "action": torch.zeros(2, 1)}, [2])
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(1000):
            assert transform._step(root, TensorDict({"observation": torch.zeros(2, 4)}, [2]))["ood_flag"].all()
    assert len(caught) == 1  # warned once
    assert transform.error_count == 1000 and len(transform.errors) == 100 and "broken model" in transform.errors[-1]


def test_soak_interrupted_reports_the_complete_windows(monkeypatch):
    """Ctrl-C after two windows: a report over those two windows, marked interrupted (how a long soak is cut short)."""
    calls = {"n": 0}
    real = soak.rss_mb

    def rss_then_interrupt():
        calls["n"] += 1
        if calls["n"] == 4:  # before the run, two windows, then Ctrl-C
            raise KeyboardInterrupt
        return real()

    monkeypatch.setattr(soak, "rss_mb", rss_then_interrupt)
    report = run_soak(SoakConfig(steps=10_000, envs=2, window=200, fit_episodes=2, fit_epochs=1, progress=False))
    assert report["interrupted"] and len(report["windows"]) == 2 and report["steps"] == 600
    assert "passed" in report["verdict"] and torch.get_num_threads() == 1
