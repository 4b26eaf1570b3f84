"""The committed benchmark records (docs/data/**/benchmark/TASK.json) are reproduced from their seeds."""
from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path

import pytest

from torchrl_ood.benchmark.config import BenchmarkConfig
from torchrl_ood.benchmark.episodes import collect_episodes_for
from torchrl_ood.benchmark.export import episode_lengths, export_task
from torchrl_ood.benchmark.protocol import run_benchmark
from torchrl_ood.benchmark.reproduce import TOLERANCES, deviations, out_of_tolerance
from torchrl_ood.benchmark.store import RunStore
from torchrl_ood.trainers.loader import policy_sha256, resolve_policy

DATA = Path(__file__).resolve().parents[1] / "docs" / "data"
REFERENCE = DATA / "reference" / "benchmark" / "cartpole.json"
RECORDS = sorted(DATA.glob("**/benchmark/*.json"))


def test_reference_cell_is_recollected_and_rescored_from_its_seeds(tmp_path):
    """Catches: collection that depends on anything but the recorded config and seeds (unseeded draws, injection
    steps), and metrics that drift from the committed ones by more than the tolerance measured between two machines
    (torchrl_ood.benchmark.reproduce.TOLERANCES; float results are not bit-identical across CPUs).

    Mutations seen to fail: ``episode_seed`` hashing ``index + 1`` (the seeds differ); the perturbed envs seeded
    with ``seed + 1`` while ``seed`` is recorded (AP and return out of tolerance)."""
    committed = json.loads(REFERENCE.read_text())
    config = BenchmarkConfig(**committed["config"])
    run_benchmark(config, tmp_path, progress=False)
    ours = export_task(RunStore(tmp_path), "cartpole")
    for condition, episodes in committed["episodes"].items():
        assert ours["episodes"][condition]["seeds"] == episodes["seeds"], condition
    assert out_of_tolerance(deviations(ours, committed)) == {}


def test_reproduction_tolerances_catch_a_real_change():
    """The tolerance is tight enough to see a change of the detector: the same record with KNN+ rows replaced by
    another detector's scores, or a return off by 5 %, is out of tolerance."""
    committed = json.loads(REFERENCE.read_text())
    shifted = copy.deepcopy(committed)
    for row in shifted["rows"]:
        row["return"] = row["return"] * 1.05
        if "auroc" in row:  # perturbed cells
            row["auroc"] = row["auroc"] - 0.02
    assert set(out_of_tolerance(deviations(shifted, committed))) == {"auroc", "return"}
    assert out_of_tolerance(deviations(committed, committed)) == {}


@pytest.mark.parametrize("record", RECORDS, ids=lambda p: str(p.relative_to(DATA)))
def test_committed_record_is_self_consistent(record):
    """Catches: a record whose config hash, policy hash or condition list was edited by hand or went stale."""
    data = json.loads(record.read_text())
    assert data["config_sha256"] == hashlib.sha256(json.dumps(data["config"], sort_keys=True).encode()).hexdigest()
    assert data["policy_sha256"] == policy_sha256(data["task"]), "policy re-shipped: rerun and re-export"
    assert {row["condition"] for row in data["rows"]} <= set(data["episodes"])
    assert "nominal-fit" in data["episodes"]


@pytest.mark.slow
@pytest.mark.parametrize("record", [r for r in RECORDS if "reference" not in r.parts], ids=lambda p: p.stem)
def test_full_protocol_cell_is_recollected(record):
    """Catches: a committed full-protocol record whose episodes cannot be recollected from their seeds — seeds and
    episode count exactly; the steps (where recorded) and the mean return within the tolerance measured between
    machines (episodes that end early shift by a few steps on another CPU)."""
    data = json.loads(record.read_text())
    config = BenchmarkConfig(**data["config"])
    condition = sorted(c for c in data["episodes"] if c not in ("nominal-fit", "nominal"))[0]
    policy, _ = resolve_policy(data["task"], config.policy)
    episodes, seeds = collect_episodes_for(config, data["task"], condition, policy)
    assert seeds == data["episodes"][condition]["seeds"]
    steps = episode_lengths(episodes)
    assert len(steps) == len(seeds)
    recorded = data["episodes"][condition].get("steps")
    if recorded is not None:
        assert abs(sum(steps) - sum(recorded)) <= TOLERANCES["count"] * sum(recorded)
    committed_return = next(r["return"] for r in data["rows"] if r["condition"] == condition and "return" in r)
    ours = episodes["next", "reward"].sum().item() / len(steps)
    assert abs(ours - committed_return) <= TOLERANCES["return"] * max(1.0, abs(committed_return))


@pytest.mark.parametrize("record", sorted(DATA.glob("**/*.json")), ids=lambda p: str(p.relative_to(DATA)))
def test_every_data_file_records_its_machine_and_versions(record):
    """Catches: a generator that writes a result file without its provenance (torchrl_ood.provenance): the CPU, the
    core count and the versions of the libraries that change results."""
    made = json.loads(record.read_text())["provenance"]
    assert {"cpu", "isa", "cores", "system"} <= set(made["machine"])
    assert {"torch", "numpy", "mujoco", "gymnasium"} <= set(made["versions"])
