"""The full protocol's aims on the results page (:mod:`torchrl_ood.benchmark.protocol_summary`): each line must turn
on the figure it names. Mutations seen to fail here: comparing PEDM with the paper before rounding (pusher's 0.85
against 0.85 reads as missed), the quiet-load test dropped (a loaded run's sum reads as met), and the monitor's
detected share taken from the paper's rows instead of the calibrated-alarm rows."""
import json

from torchrl_ood.benchmark.protocol_summary import (monitor_against_knn, monitor_first_detected,
                                                    pedm_against_paper, render_protocol_summary)


def _cell(detector, auroc, task="pusher", kind=None, detected=None, scenario="force"):
    row = dict(task=task, detector=detector, scenario=scenario, severity="severe", magnitude=None, auroc=auroc)
    return {**row, "kind": kind, "detected": detected} if kind else row


def test_pedm_line_rounds_like_the_tables_and_names_the_gap():
    rows = [_cell("PEDM", 0.8481, "pusher"), _cell("PEDM", 0.70, "reacher")]
    line = pedm_against_paper(rows)  # the paper's severe PEDM: pusher 0.85, reacher 0.90
    assert "met on 1 of 2 tasks (pusher 0.85 against 0.85)" in line
    assert "missed on reacher 0.70 against 0.90, -0.20" in line


def test_monitor_lines_read_the_alarm_rows():
    rows = [_cell("KNN+", 0.9), _cell("monitor", 0.8, kind="alarm", detected=0.5),
            _cell("PEDM per-step", 0.9, kind="alarm", detected=0.7), _cell("monitor", 0.99, detected=1.0)]
    assert "missed on pusher (0.80 against 0.90)" in monitor_against_knn(rows)
    assert "missed on pusher (monitor 50 %, PEDM per-step 70 %)" in monitor_first_detected(rows)


def test_wall_time_is_met_only_on_a_quiet_machine(tmp_path):
    """Catches: a loaded run counted as quiet, or a task outside ``aim_tasks`` (here a loaded, long one) summed
    into the time aim."""
    (tmp_path / "benchmark").mkdir()
    base = dict(_data_dir=str(tmp_path), _name="s", machine="m", date="d", tasks=["pusher", "hopper"],
                config={"aim_tasks": ["pusher"]})
    extra = dict(collect_s=0.0, fit_score_s=9000.0, total_s=9000.0, load_average_start=[3, 3, 3],
                 load_average_end=[3, 3, 3])
    (tmp_path / "benchmark" / "hopper.json").write_text(json.dumps(dict(policy_sha256="y", runs=[extra], rows=[])))
    for load, verdict in ((1.5, "0.5 h in sum, met"), (2.5, "not a quiet-machine figure")):
        run = dict(collect_s=600.0, fit_score_s=1200.0, total_s=1800.0, load_average_start=[load, 1, 1],
                   load_average_end=[1, 1, 1], workers=2)
        record = dict(policy_sha256="x", runs=[run], rows=[_cell("PEDM", 0.9)])
        (tmp_path / "benchmark" / "pusher.json").write_text(json.dumps(record))
        page = render_protocol_summary(base)
        assert "the 1 tasks' full protocol (pusher)" in page and verdict in page
        assert f"| pusher | yes | 1 | 2 | 600 | 1200 | 1800 | {load:.2f} |" in page
        assert "| hopper | no | 1 | 1 | 0 | 9000 | 9000 | 3.00 |" in page  # a run without the field: 1 worker
