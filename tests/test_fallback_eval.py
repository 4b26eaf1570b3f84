"""``torchrl-ood fallback-eval``: the committed result data (coverage, episodes, policy hashes), the page generated
from it, and the bookkeeping from per-episode records to the page's figures."""
import json
import math
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule

from torchrl_ood.apps import fallback_report as report
from torchrl_ood.apps.fallback_eval import (DATA, _policies, calibration_episodes, evaluate_task, fit_monitors,
                                            onset_of, robust_stem, run, run_batched, run_switch)
from torchrl_ood.cli import build_parser
from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.envs import list_scenarios, make_env
from torchrl_ood.evaluation import collect_episodes
from torchrl_ood.fallback import FALLBACKS
from torchrl_ood.trainers.loader import POLICY_DIR, load_policy, policy_sha256, shipped_policies

torch.set_num_threads(1)
PAGE = Path(__file__).resolve().parents[1] / "docs" / "fallback-results.md"


@pytest.fixture(scope="module")
def results():
    return json.loads(DATA.read_text())


def test_committed_policy_hashes_are_the_shipped_policies(results):
    """Every policy the result data names is shipped today with the recorded SHA-256, and both policies of each
    task (primary, robust fallback where shipped) are named. Catches: a re-shipped policy without a regenerated
    page (the stale-page bug of issue 16), a robust fallback measured but not recorded."""
    for res in results["tasks"]:
        stems = [s for s in (res["task"], robust_stem(res["task"])) if s in shipped_policies()]
        assert sorted(res["policies"]) == sorted(stems)
        for stem, sha in res["policies"].items():
            assert policy_sha256(stem) == sha, f"{stem} was re-shipped: rerun `{res['command']}`"
            assert results["policies"][stem] == sha


def test_committed_data_covers_every_severe_scenario_and_condition(results):
    """Nominal and every severe scenario, >= 20 episodes per row and condition, the same env seeds in every
    condition of a row and at every budget of the trade-off, every condition the issue asks for, and the monitor
    calibrated at the 5 % budget on nominal episodes apart from the evaluation ones. Catches: a row, condition or
    budget left out, too few episodes, conditions compared on different onsets, a monitor calibrated on the
    evaluation episodes."""
    assert results["tasks"]
    for res in results["tasks"]:
        wanted = ["nominal", *[s.scenario for s in list_scenarios(res["task"], severity="severe")]]
        assert [row["scenario"] for row in res["rows"]] == wanted
        robust = robust_stem(res["task"]) in res["policies"]
        conditions = {"primary", *[f"guarded:{f}" for f in FALLBACKS]}
        conditions |= {"robust", "guarded:robust", "switch:robust"} if robust else set()
        assert res["config"]["budget"] == 0.05
        budgets = {f"{b:g}" for b in res["config"]["budgets"]}
        assert {"0.01", "0.05", "0.1", "0.2"} <= budgets | {"0.05"} and set(res["monitor"]["thresholds"]) == budgets
        calibration = range(res["monitor"]["seeds"]["calibration"][0], res["monitor"]["seeds"]["calibration"][1] + 1)
        train = range(res["monitor"]["seeds"]["train"][0], res["monitor"]["seeds"]["train"][1] + 1)
        assert len(calibration) == res["monitor"]["calibration_episodes"] and not set(calibration) & set(train)
        for row in res["rows"]:
            assert set(row["conditions"]) == conditions
            assert not set(row["seeds"]) & (set(calibration) | set(train))
            assert set(row["tradeoff"]) == (budgets - {"0.05"} if robust else set())
            for records in [*row["conditions"].values(), *row["tradeoff"].values()]:
                assert len(records) >= 20
                assert [r["seed"] for r in records] == row["seeds"]
                assert [r["onset"] for r in records] == [onset_of(res["task"], row["scenario"], s)
                                                         for s in row["seeds"]]


def test_the_page_is_generated_from_the_data(results):
    """The page's block is ``render(data)``. Catches: a hand-edited or stale page."""
    text = PAGE.read_text()
    block = text.split("<!-- BEGIN GENERATED fallback-results -->\n")[1].split("<!-- END GENERATED")[0]
    assert block == report.render(results)
    assert results["renderer"] == "torchrl_ood.apps.fallback_report:render"


def _rec(ret=100.0, onset=50, unsafe=-1, take=-1, takes=None, steps=100, fb=0, **extra):
    return {"return": ret, "steps": steps, "onset": onset, "unsafe_at": unsafe, "takeover_at": take,
            "takeovers": int(take >= 0) if takes is None else takes, "fallback_steps": fb, **extra}


def test_summarise_counts_false_takeovers_before_the_onset_only():
    """A take-over before the onset is false, one after it is not; on a nominal episode every take-over is false
    and counted per episode. Catches: post-onset take-overs counted as false; nominal take-overs counted once."""
    s = report.summarise([_rec(take=10), _rec(take=60), _rec()])
    assert (s["takeover_share"], s["false_takeover_share"]) == (pytest.approx(2 / 3), pytest.approx(1 / 3))
    nominal = report.summarise([_rec(onset=None, take=5, takes=3), _rec(onset=None)])
    assert nominal["false_takeover_share"] == 0.5 and nominal["false_takeovers_per_episode"] == 1.5
    shadow = report.summarise([_rec(onset=None, would_takeover_at=7), _rec(onset=None, would_takeover_at=-1)])
    assert shadow["would_takeover"] and shadow["takeover_share"] == 0.5


def test_summarise_unsafe_share_time_and_intervals():
    """Unsafe share from ``unsafe_at`` (not from the episode length), time counted from the onset, 95 % Wilson
    and t intervals. Catches: short episodes taken as unsafe, time from the episode start."""
    s = report.summarise([_rec(ret=90, unsafe=80), _rec(ret=110, steps=60), _rec(ret=100, unsafe=70, onset=60)])
    assert s["unsafe_share"] == pytest.approx(2 / 3)
    assert s["median_time_to_unsafe"] == 20.0  # 80 - 50 and 70 - 60
    assert s["return"] == 100.0 and s["return_ci"] == pytest.approx(report.t_interval([90, 110, 100]))
    lo, hi = report.wilson(2, 3)
    assert lo < 2 / 3 < hi and report.wilson(0, 20)[0] == 0.0
    assert math.isnan(report.summarise([_rec()])["median_time_to_unsafe"])


def test_aims_margins():
    """Nominal: within 2 % of the primary, take-overs within the budget up to sampling (the Wilson interval's low
    end); fault: >= max(primary, robust) - 2 %, unsafe share <= min(primary's, robust's) + 5 points; on every
    row not worse than CPS. Catches: a wrong reference (min instead of max), the sign of a margin, the take-over
    aim read from the share instead of its interval."""
    nominal = {"primary": [_rec(onset=None, ret=200, would_takeover_at=-1)] * 20,
               "robust": [_rec(onset=None, ret=150)] * 20,
               "guarded:robust": [_rec(onset=None, ret=197)] * 18 + [_rec(onset=None, ret=197, take=3)] * 2,
               "switch:robust": [_rec(onset=None, ret=200)] * 20}
    fault = {"primary": [_rec(ret=100, unsafe=70)] * 10 + [_rec(ret=100)] * 10,
             "robust": [_rec(ret=120, unsafe=70)] * 2 + [_rec(ret=120)] * 18,
             "guarded:robust": [_rec(ret=110, unsafe=60)] * 4 + [_rec(ret=110)] * 16,
             "switch:robust": [_rec(ret=112, unsafe=60)] * 3 + [_rec(ret=112)] * 17}
    checks = report.aims({"config": {"budget": 0.05}, "rows": [{"scenario": "nominal", "conditions": nominal},
                                                                {"scenario": "force", "conditions": fault}]})
    by = {(a["scenario"], a["aim"]): a for a in checks}
    assert by["nominal", "return"]["met"] and by["nominal", "cps_return"]["met"]
    takeovers = by["nominal", "takeovers"]  # 2 of 20 = 10 % > 5 %, but its interval [2.8 %, 30 %] reaches 5 %
    assert takeovers["value"] == 0.1 and takeovers["met"] and takeovers["low"] == pytest.approx(report.wilson(2, 20)[0])
    miss = by["force", "return"]
    assert not miss["met"] and miss["margin"] == pytest.approx(110 - 117.6)
    unsafe = by["force", "unsafe"]  # 20 % against min(50 %, 10 %) + 5 points = 15 %
    assert not unsafe["met"] and unsafe["margin"] == pytest.approx(-0.05)
    assert by["force", "cps_return"]["met"] and by["force", "cps_unsafe"]["met"]  # 110 >= 109.8; 20 % <= 15 % + 5 points
    assert set(by) == {("nominal", "return"), ("nominal", "takeovers"), ("nominal", "cps_return"),
                       ("nominal", "cps_unsafe"), ("force", "return"), ("force", "unsafe"), ("force", "cps_return"),
                       ("force", "cps_unsafe")}


def test_why_missed_names_an_unseen_fault_and_a_hurt_fallback():
    """A fault taken over after its onset in under half the episodes is 'not seen'; a robust fallback unsafe alone
    as often as the primary is 'hurt by the fault'; guarded worse than both alone is a costly hand-over; a fault
    seen early by a fallback that holds gives no reason.
    Catches: reasons stated that the row's data does not support."""
    seen = {"primary": [_rec(unsafe=90)] * 4, "robust": [_rec()] * 4, "guarded:robust": [_rec(take=52)] * 4}
    assert report.why_missed({"conditions": seen}) == []
    unseen = {**seen, "guarded:robust": [_rec(take=52)] + [_rec()] * 3}
    assert report.why_missed({"conditions": unseen}) == ["the monitor took over after the onset in 25 % of episodes"]
    late = {**seen, "guarded:robust": [_rec(take=95)] * 4}
    assert "after the onset, the primary alone fails after 40" in report.why_missed({"conditions": late})[0]
    hurt = {**seen, "robust": [_rec(unsafe=80)] * 4}
    assert report.why_missed({"conditions": hurt})[0].startswith("the robust fallback is itself hurt")
    handover = {"primary": [_rec(unsafe=90)] * 2 + [_rec()] * 2, "robust": [_rec()] * 4,
                "guarded:robust": [_rec(take=52, unsafe=90)] * 4}  # worse than either alone
    assert report.why_missed({"conditions": handover})[0].startswith("guarded is worse than either policy alone")


def test_tradeoff_merges_the_evaluation_budget_with_the_recalibrated_ones():
    """The trade-off's column at the evaluation budget is ``guarded:robust``; the other budgets come from the
    row's ``tradeoff`` runs, in increasing order. Catches: the evaluation budget's column read from nowhere or
    twice, budgets out of order."""
    row = {"scenario": "force", "conditions": {"guarded:robust": [_rec(ret=150.0)]},
           "tradeoff": {"0.2": [_rec(ret=120.0, unsafe=70)], "0.01": [_rec(ret=90.0)]}}
    table = report.tradeoff({"config": {"budget": 0.05}, "rows": [row]})
    assert list(table) == [0.01, 0.05, 0.2]
    assert [table[b]["force"]["return"] for b in table] == [90.0, 150.0, 120.0]
    assert table[0.2]["force"]["unsafe_share"] == 1.0
    nominal = {"scenario": "nominal", "conditions": {"primary": [_rec(onset=None, ret=200.0)] * 2,
                                                     "guarded:robust": [_rec(onset=None, ret=200.0)] * 2},
               "tradeoff": {"0.2": [_rec(onset=None, ret=200.0, take=3)] * 2, "0.01": [_rec(onset=None)] * 2}}
    svg = report.tradeoff_plot({"config": {"budget": 0.05}, "rows": [nominal, row]})
    takeovers, unsafe, returns = [[float(pt.split(",")[1]) for pt in line.split('"')[0].split()]
                                  for line in svg.split('points="')[1:]]
    top, bottom = 20.0, 160.0  # the plot's 100 % and 0 % lines
    assert takeovers == [bottom, bottom, top] and unsafe == [bottom, bottom, top]
    assert returns == pytest.approx([bottom - (bottom - top) * r / 200 for r in (90.0, 150.0, 120.0)], abs=0.1)


def test_monitors_per_budget_share_one_pedm_and_their_calibration_split():
    """``fit_monitors``: one PEDM, calibrated by ``fit_monitor`` on nominal episodes of seeds apart from the
    training ones, the same standardisation / threshold split at every budget, so a larger budget gives a
    lower threshold, and an evaluation monitor whose held-out nominal alarms stay near its budget. Catches:
    a PEDM retrained per budget, calibration on the training episodes, budgets swapped."""
    cfg = {"budget": 0.2, "budgets": [0.5], "fit_episodes": 2, "max_epochs": 1, "seed": 0}
    monitors, info = fit_monitors("cartpole", load_policy("cartpole"), cfg)
    assert list(monitors) == [0.2, 0.5] and monitors[0.2].base is monitors[0.5].base
    assert [m.calibration_["target"] for m in monitors.values()] == [0.2, 0.5]
    assert {m.calibration_["episodes"] for m in monitors.values()} == {info["threshold_episodes"]}
    assert info["threshold_episodes"] + info["standardisation_episodes"] == calibration_episodes([0.2, 0.5]) == 9
    assert info["thresholds"]["0.2"] > info["thresholds"]["0.5"]
    assert info["seeds"] == {"train": [100_000, 100_001], "calibration": [200_000, 200_008]}


@pytest.fixture(scope="module")
def tiny_monitor():
    policy = TensorDictModule(lambda o: (-4 * o[..., 1:2] - o[..., 3:4]).clamp(-3, 3), in_keys=["observation"],
                              out_keys=["action"])
    data = collect_episodes(make_env("cartpole", seed=0), policy, 3, 60)
    return policy, PEDM.fit(data, hidden=(16,), max_epochs=2, progress=False).calibrate(data, rule="max")


def test_guarded_records_match_the_rollout(tiny_monitor):
    """Records of a guarded batched run: seeds, onsets from the env's schedule, take-over at the first
    ``fallback_active`` step, returns equal to the rollout's rewards. Catches: bookkeeping off by a step or
    reading another sub-env's episode."""
    policy, detector = tiny_monitor
    seeds = [7, 8]
    records, runs = run_batched("cartpole", "force", seeds, policy, detector, "neutral", {"mode": "latch"})
    for rec, run in zip(records, runs):
        active = run["fallback_active"].flatten()
        assert rec["takeover_at"] == (int(active.nonzero()[0]) if active.any() else -1)
        assert rec["fallback_steps"] == int(active.sum()) and rec["steps"] == len(run)
        assert rec["return"] == pytest.approx(float(run["next", "reward"].sum()), abs=1e-3)
        label = run["next", "ood_label"].flatten()
        if label.any():
            assert int(label.nonzero()[0]) == rec["onset"]
    assert [r["onset"] for r in records] == [onset_of("cartpole", "force", s) for s in seeds]


def test_switch_counts_the_steps_it_hides(tiny_monitor):
    """ConditionalPolicySwitch steps the fallback inside ``env.step``: the record's env steps include those, the
    rollout does not. Catches: returns or steps read from the visible rollout only."""
    policy, detector = tiny_monitor
    always = PEDM.fit(collect_episodes(make_env("cartpole", seed=1), policy, 2, 30), hidden=(8,), max_epochs=1,
                      progress=False)
    always.threshold_ = -1e9  # flags every step
    (rec,) = run_switch("cartpole", None, [3], policy, always, policy)
    assert rec["fallback_steps"] > 0 and rec["takeover_at"] >= 1 and rec["steps"] > rec["fallback_steps"]


def test_command_is_registered():
    args = build_parser().parse_args(["fallback-eval", "--tasks", "cartpole", "--fallbacks", "damping"])
    assert args.tasks == ["cartpole"] and args.fallbacks == ["damping"] and args.mode == "latch"
    assert args.episodes >= 20 and args.budget == 0.05 and args.budgets == [0.01, 0.05, 0.1, 0.2]
    args = build_parser().parse_args(["fallback-eval", "--budget", "0.1", "--budgets", "0.1", "0.3", "--fallbacks"])
    assert args.budget == 0.1 and args.budgets == [0.1, 0.3] and args.fallbacks == []


def test_a_robust_candidate_is_recorded_under_its_own_file(tmp_path):
    """``--robust FILE`` evaluates a candidate fallback: the record hashes that file under its stem, never the
    shipped fallback's name, and the option takes one task. Catches: a candidate's results filed under the shipped
    fallback's hash (mutation seen to fail it: ``_policies`` hashing ``robust_stem(task)`` always)."""
    candidate = tmp_path / "hopper-candidate.safetensors"
    candidate.write_bytes((POLICY_DIR / "hopper-robust.safetensors").read_bytes() + b" ")
    hashes = _policies("hopper", {"robust": str(candidate)})
    assert hashes == {"hopper": policy_sha256("hopper"), "hopper-candidate": policy_sha256(path=candidate)}
    assert _policies("hopper", {"robust": None})["hopper-robust"] == policy_sha256("hopper-robust")
    for tasks, path in ((["hopper", "cartpole"], candidate), (["hopper"], tmp_path / "missing.safetensors")):
        with pytest.raises(SystemExit, match="--robust takes the policy file of one task"):
            run({"tasks": tasks, "robust": str(path), "threads": 1}, tmp_path / "out.json")
    args = build_parser().parse_args(["fallback-eval", "--tasks", "hopper", "--robust", str(candidate)])
    assert args.robust == str(candidate)


@pytest.mark.slow
def test_evaluate_task_end_to_end():
    """A tiny evaluation of cartpole (2 episodes per row, a 1-epoch monitor): every condition and budget recorded
    on the same seeds, the shadow mode changes no action (its returns are the primary's alone), and the page
    renders the aims and the trade-off. Catches: wiring between the monitor, the conditions and the page."""
    cfg = {"tasks": ["cartpole"], "fallbacks": ["neutral"], "mode": "latch", "episodes": 2, "budget": 0.2,
           "budgets": [0.5], "fit_episodes": 2, "max_epochs": 1, "scenarios": ["force"], "seed": 0, "threads": 1,
           "damping_gain": 0.1, "switch": True}
    res = evaluate_task("cartpole", cfg)
    for row in res["rows"]:
        assert set(row["conditions"]) == {"primary", "robust", "guarded:robust", "guarded:neutral", "switch:robust"}
        assert list(row["tradeoff"]) == ["0.5"] and [r["seed"] for r in row["tradeoff"]["0.5"]] == row["seeds"]
        alone, _ = run_batched("cartpole", None if row["scenario"] == "nominal" else row["scenario"], row["seeds"],
                               load_policy("cartpole"))
        assert [r["return"] for r in row["conditions"]["primary"]] == [r["return"] for r in alone]
    res.update(config=cfg, command="test", machine="m", date="d", policies={}, provenance={
        "machine": {"cpu": "cpu"}, "versions": dict.fromkeys(("torch", "torchrl", "gymnasium", "mujoco"), "0")})
    page = report.render({"tasks": [res]})
    assert "| threshold |" in page and "budget 50 %" in page and "take-overs ≤ budget" in page


def test_switching_rules_pair_only_the_same_seeds():
    """Catches: two rules' rows compared on different episodes (a silent wrong pairing)."""
    from torchrl_ood.apps.fallback_rules import compare_rows
    ep = lambda seed: {"seed": seed, "return": 1.0, "unsafe_at": -1}
    a = {"scenario": "force", "conditions": {"guarded:robust": [ep(0), ep(1)]}}
    b = {"scenario": "force", "conditions": {"guarded:robust": [ep(1), ep(0)]}}
    with pytest.raises(ValueError, match="force: the two runs did not evaluate the same seeds"):
        compare_rows(a, b)
    assert compare_rows(a, a)["p"] == 1.0
