"""``torchrl-ood demo``: the same seed prints the same rows, and ``--record`` writes a complete docs data file."""
import json

import pytest

from torchrl_ood.apps.docs_pages import REQUIRED_FIELDS, outdated_policies, render_page
from torchrl_ood.apps.demo import render_record, run_demo

# Seconds: random actions on dm-control cartpole (no early termination, so full 200-step episodes), a tiny fit.
TINY = dict(task="dm-cartpole", episodes=3, calibration_episodes=24, test_episodes=1, scenarios=["action_noise"],
            policy="random", max_epochs=1)


def _without_timings(lines):
    return [line for line in lines if "wall time" not in line and "fitted in" not in line]


def test_too_few_calibration_episodes_fail_before_any_collection(monkeypatch):
    """Mutation caught: dropping the check in ``run_demo`` (the episodes are then collected first)."""
    import torchrl_ood.apps.demo as demo
    monkeypatch.setattr(demo, "collect_episodes_batched", lambda *a, **k: pytest.fail("collected episodes"))
    with pytest.raises(ValueError, match="needs at least 24 calibration episodes, got 23"):
        run_demo(**{**TINY, "calibration_episodes": 23})


def test_same_seed_same_output_and_record_is_complete(tmp_path, capsys):
    """Two runs with the same seed in one process print the same rows; another seed does not.

    Mutation caught (checked): ``run_demo`` without ``torch.manual_seed(seed)`` (the random actions then come
    from wherever the caller left torch's generator, so the second run differs from the first).
    """
    first = run_demo(**TINY, seed=0, record=str(tmp_path / "a.json"))
    printed_first = capsys.readouterr().out.splitlines()
    again = run_demo(**TINY, seed=0, record=str(tmp_path / "b.json"))
    printed_again = capsys.readouterr().out.splitlines()
    assert json.dumps(first) == json.dumps(again)
    assert _without_timings(printed_first) == _without_timings(printed_again)
    assert json.dumps(run_demo(**TINY, seed=1)) != json.dumps(first)

    data = json.loads((tmp_path / "a.json").read_text())
    assert set(REQUIRED_FIELDS) <= set(data) and data["policies"] == {} and not outdated_policies(data)
    assert data["output"] == [line for line in printed_first if line]  # exactly what was printed
    assert data["seeds"]["scenario_envs"] == {"action_noise": 1} and data["config"]["task"] == "dm-cartpole"
    assert data["command"].startswith("torchrl-ood demo --task dm-cartpole")
    block = render_record(data)
    assert data["output"][0] in block and data["command"] in block and data["date"] in block
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    (data_dir / "quickstart-demo.json").write_text(json.dumps(data))
    page = "<!-- BEGIN GENERATED quickstart-demo -->\nSTALE\n<!-- END GENERATED quickstart-demo -->\n"
    assert "STALE" not in render_page(page, data_dir) and data["output"][-1] in render_page(page, data_dir)


def test_record_names_the_shipped_policy_by_its_hash(tmp_path):
    """Mutation caught (checked): a record whose ``policies`` hashes another file than the policy that ran."""
    run_demo(task="cartpole", episodes=3, test_episodes=1, scenarios=["force"], max_epochs=1,
             record=str(tmp_path / "r.json"))
    data = json.loads((tmp_path / "r.json").read_text())
    assert list(data["policies"]) == ["cartpole"] and not outdated_policies(data)


def test_a_record_from_an_earlier_demo_says_so_and_a_current_one_does_not():
    """The quickstart's block explains which demo made it. Mutation caught (checked): ``render_record`` without the
    header comparison (the note on every block, or on none: the page then explains columns the demo no longer
    prints without a word)."""
    from torchrl_ood.apps.demo import format_table

    row = dict(scenario="force", episodes=5, detected_share=0.8, median_delay=3.0, nominal_false_alarms=0.05,
               held_out_episodes=20, false_alarm_episodes=0.0, auroc=0.9, ap=0.8, **{"return": 100.0})
    record = dict(command="torchrl-ood demo", date="d", machine="m", versions={"torch": "2"}, policies={},
                  output=["fitted", *format_table([row]).splitlines()])
    block = render_record(record)
    assert "earlier version" not in block and "| episodes | perturbed episodes of the row" in block
    old = dict(record, output=["scenario | AUROC | AP | flags before", "--- | --- | --- | ---", "force | 0.5 | 0.5 | 0%"])
    block = render_record(old)
    assert block.startswith("This record comes from an earlier version of the demo")
    assert format_table([]).splitlines()[0] in block and "| flags before |" in block
