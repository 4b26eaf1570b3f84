"""Smoke test of ``torchrl-ood sequential-eval``: tiny PEDM, random actions, early onsets."""
import json

from torchrl_ood.cli import main


def test_sequential_eval_cli_writes_one_row_per_scenario_and_detector(tmp_path, capsys):
    out = tmp_path / "seq.json"
    main(["sequential-eval", "--task", "cartpole", "--policy", "random", "--train-episodes", "4",
          "--calibration-episodes", "20", "--heldout-episodes", "5", "--test-episodes", "2", "--max-onset", "3",
          "--severities", "severe", "minor", "--scenarios", "action_offset", "--max-epochs", "1", "--out", str(out)])
    result = json.loads(out.read_text())
    detectors = ["step-max", "step", "cusum k=0.5", "cusum k=2", "cusum-t k=0.5", "ewma", "window"]
    assert [(r["severity"], r["detector"]) for r in result["rows"]] == \
        [(sev, d) for sev in ("severe", "minor") for d in detectors]
    assert set(result["nominal_false_alarm_rate"]) == set(detectors)
    assert all(0.0 <= r["flagged"] <= 1.0 and r["episodes"] == 2 for r in result["rows"])
    assert result["online_offline_gap"] < 1e-3
    assert "| severe | action_offset | cusum k=0.5 |" in capsys.readouterr().out
