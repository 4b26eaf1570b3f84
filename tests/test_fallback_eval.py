"""The fallback measurement: the committed table exists and covers every severe scenario of its tasks; the report
format; the command is registered."""
import json
from pathlib import Path

from torchrl_ood.cli import build_parser
from torchrl_ood.envs import list_scenarios
from torchrl_ood.fallback_eval import format_report

ROOT = Path(__file__).resolve().parents[1]
TABLE = ROOT / "docs" / "fallback-results.md"


def test_the_measurement_table_exists_and_covers_every_severe_scenario():
    text = TABLE.read_text()
    data = json.loads(TABLE.with_suffix(".json").read_text())
    assert data["command"] in text and data["config"]["fallbacks"]
    for res in data["results"]:
        assert f"## {res['task']} " in text
        wanted = ["nominal", *[s.scenario for s in list_scenarios(res["task"], severity="severe")]]
        assert [row["scenario"] for row in res["rows"]] == wanted
        for row in res["rows"]:
            assert f"| {row['scenario']} |" in text
            assert set(row["fallback"]) == set(data["config"]["fallbacks"])
            for figures in row["fallback"].values():
                assert 0.0 <= figures["activation_rate"] <= 1.0


def test_report_format():
    row = lambda name, auroc: {"scenario": name, "auroc": auroc, "flag_rate": 0.5, "false_alarm_rate": 0.0,  # noqa: E731
                               "return_unmonitored": 90.0,
                               "fallback": {"neutral": {"return": 80.0, "activation_rate": 0.25, "episode_length": 9}}}
    result = {"task": "cartpole", "env_id": "InvertedPendulum-v5", "horizon": 200, "nominal_transitions": 100,
              "threshold": 1.5, "wall_s": 60.0, "rows": [row("nominal", float("nan")), row("force", 0.9)]}
    config = {"fallbacks": ["neutral"], "mode": "latch", "n": 1, "m": 1, "machine": "x", "threads": 1,
              "json": "r.json", "damping_gain": 0.1, "max_epochs": 40, "episodes": 15, "validation": 2, "rule": "max", "test_episodes": 5}
    text = format_report([result], config, 120.0, "torchrl-ood fallback-eval")
    assert "| nominal | – | 50% | 0% | 90 | 90 | 80 (25%) |" in text
    assert "| force | 0.90 | 50% | 0% | 90 | 90 | 80 (25%) |" in text
    assert "`torchrl-ood fallback-eval` in 2.0 min" in text


def test_command_is_registered():
    args = build_parser().parse_args(["fallback-eval", "--tasks", "cartpole", "--fallbacks", "damping"])
    assert args.tasks == ["cartpole"] and args.fallbacks == ["damping"] and args.mode == "latch"
