"""``torchrl-ood fallback-eval``: the committed result data (coverage, episodes, policy hashes), the page generated
from it, and the bookkeeping from per-episode records to the page's figures."""
import json
import math
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule

from torchrl_ood.apps import fallback_report as report
from torchrl_ood.apps.fallback_eval import DATA, onset_of, robust_stem, run_batched, run_switch
from torchrl_ood.cli import build_parser
from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.envs import list_scenarios, make_env
from torchrl_ood.evaluation import collect_episodes
from torchrl_ood.fallback import FALLBACKS
from torchrl_ood.trainers.loader import policy_sha256, shipped_policies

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
    condition of a row, and every condition the issue asks for. Catches: a row or a condition left out, too few
    episodes, conditions compared on different onsets."""
    assert results["tasks"]
    for res in results["tasks"]:
        wanted = ["nominal", *[s.scenario for s in list_scenarios(res["task"], severity="severe")]]
        assert [row["scenario"] for row in res["rows"]] == wanted
        robust = robust_stem(res["task"]) in res["policies"]
        conditions = {"primary", *[f"guarded:{f}" for f in FALLBACKS]}
        conditions |= {"robust", "guarded:robust", "switch:robust"} if robust else set()
        for row in res["rows"]:
            assert set(row["conditions"]) == conditions
            for records in row["conditions"].values():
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
    """Nominal: within 2 % of the primary and <= 5 % take-overs; fault: >= max(primary, robust) - 2 % and unsafe
    share <= half the primary's. Catches: a wrong reference (min instead of max), the sign of a margin."""
    nominal = {"primary": [_rec(onset=None, ret=200, would_takeover_at=-1)] * 20,
               "robust": [_rec(onset=None, ret=150)] * 20,
               "guarded:robust": [_rec(onset=None, ret=197)] * 19 + [_rec(onset=None, ret=197, take=3)]}
    fault = {"primary": [_rec(ret=100, unsafe=70)] * 10 + [_rec(ret=100)] * 10,
             "robust": [_rec(ret=120)] * 20, "guarded:robust": [_rec(ret=110, unsafe=60)] * 4 + [_rec(ret=110)] * 16}
    checks = report.aims({"rows": [{"scenario": "nominal", "conditions": nominal},
                                   {"scenario": "force", "conditions": fault}]})
    by = {(a["scenario"], a["aim"]): a for a in checks}
    assert by["nominal", "return >= primary - 2 %"]["met"]
    assert by["nominal", "take-overs <= 5 % of episodes"]["met"]
    miss = by["force", "return >= max(primary, robust) - 2 %"]
    assert not miss["met"] and miss["margin"] == pytest.approx(110 - 117.6)
    assert by["force", "unsafe share <= half the primary's"]["met"]  # 20 % <= 25 %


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
    records, runs = run_batched("cartpole", "force", seeds, policy, detector, "neutral", "latch")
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
    assert args.episodes >= 20
