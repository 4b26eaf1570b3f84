"""The benchmark protocol end to end on a tiny configuration: outputs, resumability, pool / Ray = in-process."""
import datetime
import json
import shutil

import pytest
import torch

from torchrl_ood.benchmark import BenchmarkConfig, run_benchmark
from torchrl_ood.benchmark.registry import get_detector_spec, register_detector
from torchrl_ood.benchmark.store import RunStore
from torchrl_ood.cli import main

TINY_PEDM = {"hidden": [32, 32], "max_epochs": 2, "particles": 16}
TINY_DETECTORS = ["PEDM", "PEDM-pdf", "PEDM-mean", "PEDM-1det", "KNN+", "LSTM"]  # LSTM: a sequence detector


def tiny(**overrides) -> BenchmarkConfig:
    kwargs = dict(tasks=["dm-cartpole"], scenarios=["force", "action_factor"], severities=["severe"],
                  detectors=TINY_DETECTORS, episodes=2, nominal_episodes=4, magnitudes=[0.5], policy="random",
                  pedm=TINY_PEDM, params={"LSTM": {"max_epochs": 1, "num_layers": 1}})
    kwargs.update(overrides)
    return BenchmarkConfig(**kwargs)


def _metrics(store: RunStore) -> dict:
    keep = ("auroc", "ap", "fpr95", "alarms", "return", "thresholds", "seeds")
    return {(c["task"], c["detector"], c["condition"]): {k: c.get(k) for k in keep} for c in store.cells()}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("bench")
    summary = run_benchmark(tiny(), out, progress=False)
    return out, summary


def test_end_to_end_outputs(tiny_run):
    out, summary = tiny_run
    store = RunStore(out)
    conditions = {"nominal", "force-severe", "action_factor-severe", "force-severe@0.5"}
    assert summary["cells_computed"] == len(TINY_DETECTORS) * len(conditions)
    cells = store.cells()
    assert {(c["detector"], c["condition"]) for c in cells} == {(d, c) for d in TINY_DETECTORS for c in conditions}
    for c in cells:
        assert BenchmarkConfig(**c["config"]) == tiny()  # every result carries its config
        assert len(c["seeds"]) == 2 and len(set(c["seeds"])) == 2
        if c["condition"] != "nominal":
            assert 0.0 <= c["auroc"] <= 1.0 and set(c["alarms"]) == {"mean", "max", "k_max"}
            assert c["alarms"]["k_max"]["f1"] is not None
    assert c["thresholds"]["k_max"] == pytest.approx(1.5 * c["thresholds"]["max"])
    for stem in ("table2_severe", "table4_scoring", "table5_f1", "alarms", "table7_per_disturbance"):
        assert (out / "tables" / f"{stem}.csv").exists() and (out / "tables" / f"{stem}.md").exists()
    table2 = (out / "tables" / "table2_severe.md").read_text()
    assert "(paper)" in table2 and "| KNN+ |" in table2 and "| LSTM |" in table2
    assert {p.name for p in summary["plots"]} == {f"fig{i}-dm-cartpole.png" for i in (1, 2, 3, 4)}
    assert BenchmarkConfig.from_json((out / "config.json").read_text()) == tiny()


def test_episodes_have_per_episode_seeds_and_injection_steps(tiny_run):
    data, seeds = RunStore(tiny_run[0]).read_episodes("dm-cartpole", "force-severe")
    onsets = [int(data[data["collector", "traj_ids"] == i]["next", "ood_label"].flatten().nonzero()[0])
              for i in range(2)]
    assert seeds == [tiny().episode_seed("dm-cartpole", "force-severe", i) for i in range(2)]
    assert all(2 <= o < 200 for o in onsets) and onsets[0] != onsets[1]


def test_rerun_recomputes_nothing(tiny_run):
    out, _ = tiny_run
    files = sorted(p for p in out.rglob("*") if p.suffix in (".json", ".pt", ".safetensors"))
    before = {p: p.stat().st_mtime_ns for p in files if p.name != "config.json"}
    summary = run_benchmark(tiny(), out, progress=False)
    assert summary["cells_computed"] == 0 and summary["timing"]["collect_jobs"] == 0
    started = datetime.datetime.fromisoformat(RunStore(out).runs()[-1]["started_utc"])  # each run dates itself
    assert started.tzinfo is not None and abs(datetime.datetime.now(datetime.timezone.utc) - started).days == 0
    assert {p: p.stat().st_mtime_ns for p in before} == before


def test_added_detector_reuses_the_shared_fit(tiny_run):
    out, _ = tiny_run
    model = RunStore(out).model_path("dm-cartpole", "PEDM")
    stamp = model.stat().st_mtime_ns
    summary = run_benchmark(tiny(detectors=TINY_DETECTORS + ["PEDM-cdf"]), out, progress=False)
    assert summary["cells_computed"] == 4 and model.stat().st_mtime_ns == stamp


ALARMS = ["monitor", "PEDM per-step", "PEDM + CUSUM"]


def test_calibrated_alarms_are_refused_before_anything_runs_without_calibration_episodes(tmp_path):
    """Catches: a missing check_calibration, which lets a run collect every episode before the job fails."""
    with pytest.raises(ValueError, match="need at least 9 nominal calibration episodes"):
        run_benchmark(tiny(detectors=ALARMS, calibration_episodes=8, false_alarm_rate=0.2), tmp_path, progress=False)
    assert not any(tmp_path.iterdir())


def test_calibrated_alarms_join_a_stored_run_on_its_fit_with_their_own_table(tiny_run, tmp_path):
    """Catches: alarm cells mixed into the paper's tables (all_tables' filter), an alarm refitting PEDM, a nominal
    cell without its held-out false alarms, and stored calibration episodes of another count used silently."""
    out = tmp_path / "copy"
    shutil.copytree(tiny_run[0], out)
    model = RunStore(out).model_path("dm-cartpole", "PEDM")
    stamp = model.stat().st_mtime_ns
    config = tiny(detectors=ALARMS, calibration_episodes=9, false_alarm_rate=0.2)
    summary = run_benchmark(config, out, progress=False)
    assert summary["cells_computed"] == 3 * 4 and model.stat().st_mtime_ns == stamp
    cells = [c for c in RunStore(out).cells() if c["detector"] in ALARMS]
    assert {c["kind"] for c in cells} == {"alarm"} and all(c["false_alarm_rate"] == 0.2 for c in cells)
    nominal = [c for c in cells if c["condition"] == "nominal"]
    assert all(c["episodes"] == 2 and 0 <= c["false_alarms"] <= 2 for c in nominal)
    assert all(0 <= c["detected"] + c["pre_onset"] <= 1 for c in cells if c["condition"] != "nominal")
    tables = summary["tables"]
    assert tables["calibrated_alarms"].header == ["task", "scenario", "severity", *ALARMS]
    assert all(row[0] not in ALARMS for row in tables["table2_severe"].rows)
    with pytest.raises(ValueError, match="holds 9 nominal-cal episodes"):
        shutil.rmtree(out / "cells" / "dm-cartpole" / "monitor")
        run_benchmark(tiny(detectors=ALARMS, calibration_episodes=10, false_alarm_rate=0.2), out, progress=False)


def test_peers_join_a_stored_run_and_dexter_c_alarms_on_dexters_fit(tiny_run, tmp_path):
    """Catches: DEXTER+C refitting DEXTER (another fit_key), its cells scored with the paper's metrics or shown in
    the paper's tables, and the peers left out of Table 2."""
    out = tmp_path / "copy"
    shutil.copytree(tiny_run[0], out)
    run_benchmark(tiny(detectors=["DEXTER", "EpisodeMeanRBF"]), out, progress=False)
    model = RunStore(out).model_path("dm-cartpole", "DEXTER")
    stamp = model.stat().st_mtime_ns
    summary = run_benchmark(tiny(detectors=["DEXTER+C"], calibration_episodes=9,
                                 false_alarm_rate=0.2), out, progress=False)
    assert summary["cells_computed"] == 4 and model.stat().st_mtime_ns == stamp
    assert not RunStore(out).model_path("dm-cartpole", "DEXTER+C").exists()
    cells = {(c["detector"], c["condition"]): c for c in RunStore(out).cells()}
    assert cells["DEXTER", "force-severe"]["params"]["features"] == "catch22"
    assert cells["DEXTER+C", "force-severe"]["kind"] == "alarm"
    assert cells["DEXTER+C", "nominal"]["episodes"] == 2
    tables = summary["tables"]
    assert tables["calibrated_alarms"].header[-1] == "DEXTER+C"
    assert {"DEXTER", "EpisodeMeanRBF"} <= {row[0] for row in tables["table2_severe"].rows}
    assert "DEXTER+C" not in {row[0] for row in tables["table2_severe"].rows}


def test_changed_protocol_is_refused(tiny_run):
    with pytest.raises(ValueError, match="episodes"):
        run_benchmark(tiny(episodes=3), tiny_run[0], progress=False)


def test_stored_episodes_of_another_policy_are_refused(tiny_run, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(tiny_run[0], out)
    record = next((out / "episodes" / "dm-cartpole").glob("*.policy.json"))
    record.write_text(json.dumps({"policy": "random", "sha256": "0" * 64}))
    with pytest.raises(ValueError, match="collected by the policy"):
        run_benchmark(tiny(), out, progress=False)


def test_registry_is_open_to_new_detectors():
    spec = register_detector("PEDM-q90", get_detector_spec("PEDM").factory, fit_key="PEDM",
                             score_params={"aggregation": "quantile", "quantile": 0.9})
    assert get_detector_spec("PEDM-q90") is spec
    with pytest.raises(ValueError, match="registered"):
        get_detector_spec("NO-SUCH")


def test_report_only_cli(tiny_run, capsys):
    assert main(["benchmark", "--report-only", "--out", str(tiny_run[0])]) == 0
    assert "Table 2" in capsys.readouterr().out


def test_cli_reruns_a_saved_config(tiny_run, capsys):
    out = str(tiny_run[0])
    assert main(["benchmark", "--config", f"{out}/config.json", "--out", out, "--no-progress"]) == 0
    assert "0 cells computed" in capsys.readouterr().out


SMALL = dict(scenarios=["force"], detectors=["PEDM", "PEDM-1det"], magnitudes=[], nominal_episodes=3)


def test_process_pool_matches_in_process(tmp_path):
    torch.set_num_threads(1)
    run_benchmark(tiny(**SMALL), tmp_path / "serial", workers=1, progress=False)
    run_benchmark(tiny(**SMALL), tmp_path / "pool", workers=2, progress=False)
    serial, pool = _metrics(RunStore(tmp_path / "serial")), _metrics(RunStore(tmp_path / "pool"))
    assert len(serial) == 4 and serial == pool


@pytest.mark.slow  # starting a local Ray instance takes 30 s to minutes on the shared 2-core machine
def test_ray_matches_in_process(tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is an optional extra (pip install 'torchrl-ood[ray]')")
    torch.set_num_threads(1)
    run_benchmark(tiny(**SMALL), tmp_path / "serial", workers=1, progress=False)
    try:
        run_benchmark(tiny(**SMALL), tmp_path / "ray", ray_address="local", progress=False)
    finally:
        ray.shutdown()
    assert _metrics(RunStore(tmp_path / "serial")) == _metrics(RunStore(tmp_path / "ray"))
