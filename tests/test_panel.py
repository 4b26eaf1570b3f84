"""The generalisation panel: its split, its faults, and the command end to end at --quick size."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from torchrl_ood.apps.panel_report import render
from torchrl_ood.benchmark.panel import FAULTS, get_env, split, split_record
from torchrl_ood.benchmark.panel_cells import PanelConfig, check_run_dir
from torchrl_ood.benchmark.panel_detectors import get_panel_detector
from torchrl_ood.benchmark.panel_faults import damping_target, make_panel_env, perturbed_env
from torchrl_ood.benchmark.panel_policies import make_policy
from torchrl_ood.cli import main
from torchrl_ood.oracle import oracle_rollout
from torchrl_ood.transforms.perturbations import mujoco_physics

SPLIT = Path(__file__).resolve().parents[1] / "docs" / "data" / "panel" / "split.json"


def test_split_is_deterministic_balanced_and_committed():
    """Catches: a split that depends on run order or on other envs, or a rule changed without the committed data."""
    halves = split()
    assert halves == split()
    assert split(envs=["hopper"]) == {k: v for k, v in halves.items() if k[0] == "hopper"}
    for env in {e for e, _ in halves}:
        assert sum(halves[env, f] == "design" for f in FAULTS) == len(FAULTS) // 2
    committed = json.loads(SPLIT.read_text())
    record = split_record()
    assert (committed["seed"], committed["design"], committed["report"]) == (
        record["seed"], record["design"], record["report"])


@pytest.mark.parametrize("call", [lambda: get_env("nope"), lambda: split(faults=["nope"]),
                                  lambda: get_panel_detector("nope"),
                                  lambda: make_policy("swimmer", "shipped", None),
                                  lambda: make_policy("swimmer", "expert", None)])
def test_bad_names_raise_value_errors(call):
    """Catches: an unknown env / fault / detector / policy name that fails later with a KeyError or silently."""
    with pytest.raises(ValueError):
        call()


@pytest.mark.parametrize("fault", ["actuator_gain", "body_mass", "push", "joint_damping", "sensor_dead"])
def test_fault_label_onset_matches_schedule_and_model_is_restored(fault):
    """Catches: a fault whose label starts elsewhere than its onset, or a physics fault left in the model after
    its episode (the next episode's fault would take the perturbed model as nominal)."""
    env = make_panel_env("halfcheetah", horizon=30)
    model, _ = mujoco_physics(env)
    nominal = (model.body_mass.copy(), model.dof_damping.copy())
    perturbed = perturbed_env(env, fault, seed=1, obs_std=[1.0] * 17, onset=9)
    td = perturbed.rollout(30, make_policy("halfcheetah", "random-1", env)[0])
    assert int(td["next", "ood_label"][:, 0].nonzero()[0]) == 9 and bool(td["next", "ood_label"][9:].all())
    perturbed.reset()
    assert (model.body_mass == nominal[0]).all() and (model.dof_damping == nominal[1]).all()


def test_joint_damping_acts_where_the_model_has_none():
    """Catches: a damping fault that scales zeros (Swimmer's joints have no damping) and so changes nothing."""
    model, _ = mujoco_physics(make_panel_env("swimmer"))
    assert (model.dof_damping == 0).all()
    target = damping_target(model)
    hinge = model.jnt_type[model.dof_jntid] == 3
    assert (target[hinge] > 0).all()


def test_random_policies_differ_and_replay():
    """Catches: random policies that share weights across seeds, or a policy that is not reproducible."""
    env = make_panel_env("dm-cartpole", horizon=10)
    obs = env.reset()
    actions = [make_policy("dm-cartpole", p, env)[0](obs.clone())["action"] for p in ("random-0", "random-0",
                                                                                     "random-1")]
    assert torch.equal(actions[0], actions[1]) and not torch.equal(actions[0], actions[2])


def test_run_dir_refuses_other_sizes(tmp_path):
    """Catches: resuming a run directory with other sizes, mixing episodes and models of two configs."""
    check_run_dir(tmp_path, PanelConfig(envs=["reacher"]))
    with pytest.raises(ValueError, match="other sizes"):
        check_run_dir(tmp_path, PanelConfig(envs=["reacher"], per_fault=3))


def test_quick_panel_end_to_end_resumes_and_exports(tmp_path, capsys):
    """Catches: a broken panel command, a resumed run that recomputes, rows without the fields the page reads,
    or an export without its split, provenance and policy hashes."""
    out, export = tmp_path / "run", tmp_path / "panel.json"
    assert main(["panel", "--quick", "--out", str(out), "--export", str(export)]) == 0
    first = capsys.readouterr().out
    assert "measured monitor, PEDM per-step, PEDM + CUSUM, KNN+" in first
    assert main(["panel", "--quick", "--out", str(out)]) == 0
    assert capsys.readouterr().out.count("nothing (stored)") == first.count("measured")
    data = json.loads(export.read_text())
    assert {"provenance", "split", "policies", "policy_records", "config", "seeds"} <= set(data)
    assert set(data["policies"]) == {"reacher", "dm-cartpole"}
    faults = [r for r in data["rows"] if r["cell"] != "nominal"]
    nominal = [r for r in data["rows"] if r["cell"] == "nominal"]
    assert len(nominal) == 4 * 4 and len(faults) == 4 * 4 * 3
    assert all({"half", "episodes", "detected", "median_delay", "auroc"} <= set(r) for r in faults)
    assert all(r["half"] == split()[r["env"], r["cell"]] for r in faults)
    assert all({"false_alarms", "episodes", "ci"} <= set(r) for r in nominal)
    assert "visibility" not in data  # no oracle run yet: the export works without it
    page = render(data)
    assert "### Report half" in page and "| reacher | shipped |" in page
    assert main(["panel", "--quick", "--out", str(out), "--visibility", "1", "--export", str(export)]) == 0
    visibility = json.loads(export.read_text())["visibility"]
    assert len(visibility) == 4 * 3 and all(v["pre_onset_max"] == 0 for v in visibility)
    assert all(v["visibility"] > 0 for v in visibility if v["cell"] == "push" and v["reached_onset"])
    assert "| visibility |" in render(json.loads(export.read_text()))


def test_panel_push_is_invisible_before_its_onset_and_visible_after():
    """Catches: an oracle whose nominal copy keeps the push (effect 0 after the onset) or leaks it before."""
    env = make_panel_env("reacher")
    perturbed = perturbed_env(env, "push", seed=3, obs_std=[1.0] * 10, onset=6)
    perturbed.set_seed(3)
    with torch.no_grad():
        run = oracle_rollout(perturbed, make_policy("reacher", "random-1", env)[0], 20)
    size = run.effect.abs().amax(-1)
    assert size[:6].max() == 0 and (size[6:] > 1e-6).all(), size
    assert run.visibility(torch.full((10,), 1e-3)) > 0


@pytest.mark.parametrize("fault, corruption", [("sensor_offset", lambda true: 2.0),
                                               ("sensor_dead", lambda true: -true)])
def test_panel_sensor_fault_effect_is_the_corruption(fault, corruption):
    """Catches: a sensor fault whose counterfactual is the corrupted reading (effect 0) or spills onto other dims."""
    env = make_panel_env("halfcheetah", horizon=30)
    perturbed = perturbed_env(env, fault, seed=5, obs_std=[1.0] * 17, onset=4)
    dim = perturbed.transform.dims[0]
    with torch.no_grad():
        run = oracle_rollout(perturbed, make_policy("halfcheetah", "random-0", env)[0], 12)
    true = run.counterfactual[4:, dim].double()
    assert (true.abs() > 1e-6).all()  # the copy reads the true state, not the corrupted one (0 for a dead sensor)
    expected = corruption(true)
    assert torch.allclose(run.effect[4:, dim], torch.as_tensor(expected, dtype=torch.float64).expand(8), atol=1e-5)
    others = [d for d in range(17) if d != dim]
    assert run.effect[:4].abs().max() == 0 and run.effect[:, others].abs().max() == 0
