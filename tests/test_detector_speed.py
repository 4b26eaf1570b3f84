"""bench-detector's figures and aims (torchrl_ood.apps.bench_detector), on tiny runs."""
import json
from pathlib import Path

import numpy as np
import pytest

from torchrl_ood.apps import bench_detector as speed
from torchrl_ood.apps import performance_page as page

SCORING = {"scoring transitions/s": 59_900.0, "share of matmul rate": 0.5, "fp32 matmul GFLOP/s": 200.0,
           "naive scorer transitions/s": 5_000.0, "speed-up vs naive": 12.0}
TRAINING = {"batched ensemble steps/s": 98.0, "member loop steps/s": 70.0, "training speed-up": 1.4}


def _row(configuration, sub_envs, added, ratio):
    return {"configuration": configuration, "sub-envs": sub_envs, "steps": 10, "ms per step": 0.5 + added,
            "ratio": ratio, "added ms per step": added, "mean ms per step": 0.7 + added}


def _online(added_1x16, added_paper, ratio_8, floors=(0.05, 0.07, 0.15, 0.17), floors_8=(1.02, 1.04, 1.06, 1.08)):
    rows = [_row("plain", 1, 0.0, 1.0), _row("plain", 8, 0.0, 1.0),
            _row(speed.FLOOR3, 8, 0.05, floors_8[0]), _row(speed.FLOOR4, 8, 0.09, floors_8[1]),
            _row(speed.FLOOR3_WEIGHTS, 8, 0.2, floors_8[2]), _row(speed.FLOOR4_WEIGHTS, 8, 0.25, 1.09),
            _row(speed.FLOOR3_WEIGHTS64, 8, 0.3, 1.1), _row(speed.FLOOR4_WEIGHTS64, 8, 0.35, floors_8[3]),
            _row(speed.FLOOR3, 1, floors[0], 1.1), _row(speed.FLOOR4, 1, floors[1], 1.1),
            _row(speed.FLOOR3_WEIGHTS, 1, floors[2], 1.2), _row(speed.FLOOR4_WEIGHTS, 1, floors[3], 1.2),
            _row(f"{speed.MONITOR}, base 1x16", 1, added_1x16, 1.1),
            _row(f"{speed.MONITOR}, base 5x4x200, K=200", 1, added_paper, 1.4),
            _row(f"{speed.MONITOR}, base 5x4x200, K=200", 8, 0.1, ratio_8)]
    for backend in speed.BACKENDS:
        rows += [_row(f"PEDM 1x16 [{backend}]", 1, added_1x16, 1.1),
                 _row(f"PEDM 5x4x200, K=200 [{backend}]", 1, added_paper, 1.4),
                 _row(f"PEDM 5x4x200, K=200 [{backend}]", 8, 0.1, ratio_8)]
    return rows


def test_aims_follow_the_printed_rule():
    """Catches: an aim called met below its target (59.9k against >= 60k was once presented as "at the line"),
    or the <= aims compared the wrong way."""
    aims = {a["figure"]: a["met"] for a in speed._aims(SCORING, TRAINING, _online(0.06, 0.21, 1.15))}
    assert aims["batched scoring transitions/s"] is False
    assert aims["batched scoring: share of the fp32 matmul rate"] and aims["ensemble training speed-up"]
    assert aims["PEDM 1x16 [torch]: added ms per step"] and not aims["PEDM 5x4x200, K=200 [torch]: added ms per step"]
    assert aims[f"{speed.MONITOR}, base 5x4x200, K=200: added ms per step"]  # 0.21 against <= 0.25
    assert aims[f"{speed.MONITOR}, base 1x16: added ms per step"]
    assert aims["PEDM 5x4x200, K=200 [numpy], 8 sub-envs: ratio to the plain batched rollout"]  # 1.15 <= 1.15
    over = {a["figure"]: a["met"] for a in speed._aims(SCORING, TRAINING, _online(0.061, 0.26, 1.16))}
    assert not any(met for figure, met in over.items() if "added ms" in figure or "sub-envs" in figure)


def test_per_step_aims_name_the_floor_of_their_entries():
    """Catches: an aim read against the wrong floor (the monitor writes a fourth entry, its attribution; a
    paper-size model's floor also reads its weights; a sub-env ratio against the floor on those sub-envs, with
    the weights in the dtype its scorer reads there) or a target below its floor not said so (mutations seen to
    fail it: ``floor`` always FLOOR3; the paper-size aims against FLOOR3 / FLOOR4; the sub-env ratios without a
    floor, or the monitor's against FLOOR3; the sub-env ratios against the entries' floors without the weights,
    or the monitor's against the float32 weights' FLOOR4_WEIGHTS)."""
    floors = (0.05, 0.07, 0.15, 0.27)
    online = _online(0.1, 0.3, 1.2, floors=floors, floors_8=(1.01, 1.03, 1.05, 1.2))
    aims = {a["figure"]: a for a in speed._aims(SCORING, TRAINING, online)}
    ratio = ", 8 sub-envs: ratio to the plain batched rollout"
    assert aims[f"PEDM 5x4x200, K=200 [numpy]{ratio}"]["floor"] == 1.05
    assert page._floor_text(aims[f"PEDM 5x4x200, K=200 [numpy]{ratio}"]) == "1.05"
    assert page._floor_text(aims[f"{speed.MONITOR}, base 5x4x200, K=200{ratio}"]) == "1.2 (target below it)"
    assert aims["PEDM 1x16 [numpy]: added ms per step"]["floor"] == 0.05
    assert aims[f"{speed.MONITOR}, base 1x16: added ms per step"]["floor"] == 0.07
    assert aims["PEDM 5x4x200, K=200 [numpy]: added ms per step"]["floor"] == 0.15
    assert aims[f"{speed.MONITOR}, base 5x4x200, K=200: added ms per step"]["floor"] == 0.27
    assert aims["batched scoring transitions/s"]["floor"] is None
    assert page._floor_text(aims[f"{speed.MONITOR}, base 1x16: added ms per step"]) == "0.07 (target below it)"
    assert page._floor_text(aims[f"{speed.MONITOR}, base 5x4x200, K=200: added ms per step"]) == \
        "0.27 (target below it)"
    assert page._floor_text(aims["PEDM 5x4x200, K=200 [numpy]: added ms per step"]) == "0.15"


def test_render_shows_every_row_and_aim():
    """Catches: the renderer dropping rows or printing "met" for an aim that is not."""
    online = _online(0.3, 0.6, 1.5)
    data = {"date": "d", "command": "c", "machine": "m", "online": online, "scoring": SCORING, "training": TRAINING,
            "config": {"task": "HalfCheetah-v5", "policy": "p", "clock (online)": "thread CPU time", "repetitions": 5},
            "aims": speed._aims(SCORING, TRAINING, online),
            "scorers": {"evicted MB": 64.0, "repetitions": 3, "rows": [{"call": "c1", "warm us": 1.0, "cold us": 2.0}]}}
    text = page.render(data)
    assert all(f"| {r['configuration']} | {r['sub-envs']} |" in text for r in online)
    assert "| c1 | 1.0 | 2.0 |" in text
    assert text.count("**NOT met**") == sum(not a["met"] for a in data["aims"]) > 0


def test_committed_record_is_complete_and_consistent():
    """Catches: docs/data/performance.json missing a run field, or an aim recorded as met against its own rule."""
    data = json.loads((Path(__file__).parents[1] / "docs" / "data" / "performance.json").read_text())
    assert {"command", "machine", "date", "config", "seeds", "policies", "renderer"} <= set(data)
    for aim in data["aims"]:
        value, target = aim["value"], aim["target"]
        assert aim["met"] == (value >= target if aim["op"] == ">=" else value <= target), aim


def test_online_rows_and_registered_detector_on_a_tiny_run():
    """Catches: a missing floor (one entry, three, four, each with the weights) / backend / sub-env row, or
    ``--detector NAME`` failing for a detector built on a base (ResidualDetector)."""
    rows = speed.bench_online(steps=5, reps=1, sub_envs=2, sub_env_steps=3,
                              detectors={"ResidualDetector": speed.fit_registered("ResidualDetector")})
    names = {(r["configuration"], r["sub-envs"]) for r in rows}
    assert ("minimal TorchRL transform (floor)", 1) in names and ("ResidualDetector", 1) in names
    assert (speed.FLOOR3, 1) in names and (speed.FLOOR4, 1) in names
    assert (speed.FLOOR3_WEIGHTS, 1) in names and (speed.FLOOR4_WEIGHTS, 1) in names
    assert {(f"PEDM 5x4x200, K=200 [{b}]", 2) for b in speed.BACKENDS} <= names
    assert {(floor, 2) for floor in (speed.FLOOR3, speed.FLOOR4, speed.FLOOR3_WEIGHTS, speed.FLOOR4_WEIGHTS,
                                     speed.FLOOR3_WEIGHTS64, speed.FLOOR4_WEIGHTS64)} <= names
    assert {(f"{speed.MONITOR}, base {size}", 1) for size in ("1x16", "5x4x200, K=200")} <= names
    assert (f"{speed.MONITOR}, base 5x4x200, K=200", 2) in names
    assert all(r["ratio"] == 1.0 for r in rows if r["configuration"] == "plain")
    with pytest.raises(ValueError, match="unknown detector 'Nope'"):
        speed.fit_registered("Nope")


def test_entry_floors_write_what_their_detectors_write():
    """Catches: the four-entry floor without its attribution entry (which would understate the monitor's floor),
    the three-entry one with it, or the weights' floors sharing one array (reading it warm from the other's step).
    Mutations seen to fail: the attribution entry dropped from ``_entry_floors``; float64 weights named as
    float32 ones."""
    weights = np.ones(8, np.float32)
    floors = {**speed._entry_floors(), **speed._entry_floors(weights),
              **speed._entry_floors(weights.astype(np.float64))}
    assert set(floors) == {speed.FLOOR3, speed.FLOOR4, speed.FLOOR3_WEIGHTS, speed.FLOOR4_WEIGHTS,
                           speed.FLOOR3_WEIGHTS64, speed.FLOOR4_WEIGHTS64}
    assert floors[speed.FLOOR4_WEIGHTS64].weights.dtype == np.float64
    for three, four in ((speed.FLOOR3, speed.FLOOR4), (speed.FLOOR3_WEIGHTS, speed.FLOOR4_WEIGHTS),
                        (speed.FLOOR3_WEIGHTS64, speed.FLOOR4_WEIGHTS64)):
        assert list(floors[three].out_keys) == ["floor", "flag", "error"]
        assert list(floors[four].out_keys) == ["floor", "flag", "error", "attribution"]
    assert floors[speed.FLOOR3].weights is None
    read = [floors[name].weights for name in (speed.FLOOR3_WEIGHTS, speed.FLOOR4_WEIGHTS)]
    assert read[0] is not read[1] and read[0] is not weights and np.array_equal(read[1], weights)


def test_online_rows_pair_the_steps(monkeypatch):
    """Catches: the added cost taken unpaired (median step minus the plain median step) instead of as the median of
    the per-step differences, a ratio that disagrees with it, or the mean column dropped."""
    def fake_times(envs, actor, steps, reps):
        plain = np.array([[1.0, 2.0, 3.0]])
        return {name: plain if name == "plain" else plain + np.array([[0.5, 0.1, 9.0]]) for name in envs}

    monkeypatch.setattr(speed, "_timed_rollouts", fake_times)
    rows = speed.bench_online(steps=3, reps=1, sub_envs=2, sub_env_steps=3)
    floor = next(r for r in rows if r["configuration"] == "minimal TorchRL transform (floor)")
    assert floor["added ms per step"] == pytest.approx(500.0)  # unpaired it would read 2.1 - 2.0 s = 100 ms
    assert floor["ms per step"] == pytest.approx(2100.0) and floor["ratio"] == pytest.approx(1.25)
    assert floor["mean ms per step"] == pytest.approx(5200.0)
    batched = next(r for r in rows if r["sub-envs"] == 2 and r["configuration"] != "plain")
    assert batched["added ms per step"] == pytest.approx(500.0)


def test_cold_scorer_rows_time_every_default_scorer():
    """Catches: a default scorer missing from the warm / cold table, or an eviction read under 64 MB (the record
    says how much it read)."""
    cold = speed.bench_cold_scorers(reps=3)
    rows = {r["call"]: r for r in cold["rows"]}
    assert {f"PEDM {size} [numpy]" for size in ("1x16", "5x4x200, K=200")} <= set(rows)
    assert {f"{speed.MONITOR}, base {size}" for size in ("1x16", "5x4x200, K=200")} <= set(rows)
    assert "one SIMD read of the 5x4x200 ensemble's weights (reference)" in rows
    assert all(r["warm us"] > 0 and r["cold us"] > 0 for r in rows.values())
    assert cold["evicted MB"] >= 64


def test_scorer_budgets_leave_the_target_minus_the_floor_in_ms():
    """Catches: a ratio aim's budget left as a ratio instead of ms of the plain batched step, the added cost read
    from another row, or a warm scorer given to a sub-env aim (mutations seen to fail it: the ratio's budget not
    scaled by the plain step; the single env's plain step used for the sub-envs)."""
    online = _online(0.1, 0.3, 1.2, floors=(0.05, 0.07, 0.15, 0.27), floors_8=(1.01, 1.03, 1.05, 1.2))
    online = [r | {"ms per step": 4.0} if (r["configuration"], r["sub-envs"]) == ("plain", 8) else r for r in online]
    scorers = {"rows": [{"call": f"{speed.MONITOR}, base 1x16", "warm us": 20.0, "cold us": 50.0}]}
    data = {"online": online, "scorers": scorers, "aims": speed._aims(SCORING, TRAINING, online)}
    budgets = {b["figure"]: b for b in page.scorer_budgets(data)}
    small = budgets[f"{speed.MONITOR}, base 1x16: added ms per step"]
    assert small["left ms"] == pytest.approx(0.06 - 0.07) and small["added ms"] == pytest.approx(0.1)
    assert small["warm ms"] == pytest.approx(0.02)
    batched = budgets["PEDM 5x4x200, K=200 [numpy], 8 sub-envs: ratio to the plain batched rollout"]
    assert batched["left ms"] == pytest.approx((1.15 - 1.05) * 4.0) and batched["added ms"] == pytest.approx(0.1)
    assert batched["warm ms"] is None
    assert "batched scoring transitions/s" not in budgets
    assert f"| {small['figure']} | -0.010 | 0.100 | 0.020 |" in page.render(
        {**data, "date": "d", "command": "c", "machine": "m", "scoring": SCORING, "training": TRAINING,
         "config": {"task": "t", "policy": "p", "clock (online)": "c", "repetitions": 1},
         "scorers": {**scorers, "evicted MB": 64.0, "repetitions": 1}})


def test_runs_table_reads_each_record_and_marks_missing_rows(tmp_path):
    """Catches: a cell taken from another sub-env count or section, or a record without a row shown as a number
    (mutation seen to fail it: the online row matched on its configuration only)."""
    old = {"date": "old", "online": [_row("plain", 1, 0.0, 1.0), _row("plain", 8, 0.0, 1.0)],
           "scoring": {"share of matmul rate": 0.25}}
    new = {"date": "new", "online": [_row("plain", 8, 2.5, 1.0), _row("plain", 1, 0.0, 1.0),
                                     _row(speed.FLOOR3, 8, 0.2, 1.25)], "scoring": {"share of matmul rate": 0.5}}
    for name, record in (("a.json", old), ("b.json", new)):
        (tmp_path / name).write_text(json.dumps(record))
    rows = [{"row": "floor 8", "configuration": speed.FLOOR3, "sub-envs": 8, "field": "ratio", "format": ".2f",
             "target": "1.15"},
            {"row": "plain 1", "configuration": "plain", "sub-envs": 1, "field": "ms per step", "format": ".3f"},
            {"row": "share", "section": "scoring", "field": "share of matmul rate", "format": ".0%"}]
    text = page.render_runs({"_data_dir": str(tmp_path), "config": {"records": ["a.json", "b.json"], "rows": rows}})
    assert "| row | old | new | target |" in text
    assert "| floor 8 | — | 1.25 | 1.15 |" in text
    assert "| plain 1 | 0.500 | 0.500 | — |" in text
    assert "| share | 25% | 50% | — |" in text


def test_runs_index_names_committed_records_of_its_machine():
    """Catches: the runs block listing a record that is not committed, or records of another machine or other
    library versions than its provenance says (it compares them side by side as one machine's runs)."""
    data_dir = Path(__file__).resolve().parents[1] / "docs" / "data"
    index = json.loads((data_dir / "performance-runs.json").read_text())
    assert index["config"]["records"][-1] == "performance.json"
    for name in index["config"]["records"]:
        made = json.loads((data_dir / name).read_text())["provenance"]
        assert (made["machine"], made["versions"]) == (index["provenance"]["machine"], index["provenance"]["versions"])
