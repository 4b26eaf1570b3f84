"""The committed benchmark records (docs/data/**/benchmark/TASK.json) are reproduced from their seeds."""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import pytest

from torchrl_ood.apps.docs_pages import shipped_policy_sha256
from torchrl_ood.benchmark.config import BenchmarkConfig
from torchrl_ood.benchmark.episodes import collect_episodes_for, resolve_policy
from torchrl_ood.benchmark.export import episodes_sha256, export_task
from torchrl_ood.benchmark.protocol import run_benchmark
from torchrl_ood.benchmark.store import RunStore

DATA = Path(__file__).resolve().parents[1] / "docs" / "data"
REFERENCE = DATA / "reference" / "benchmark" / "cartpole.json"
RECORDS = sorted(DATA.glob("**/benchmark/*.json"))
_TIMINGS = {"fit_s", "score_s"}  # wall times: the only fields a rerun may change


def _assert_close(ours, committed, path="row"):
    if isinstance(committed, dict):
        assert set(ours) == set(committed), path
        for key in committed:
            if key not in _TIMINGS:
                _assert_close(ours[key], committed[key], f"{path}.{key}")
    elif isinstance(committed, list):
        assert len(ours) == len(committed), path
        for i, (a, b) in enumerate(zip(ours, committed)):
            _assert_close(a, b, f"{path}[{i}]")
    elif isinstance(committed, float):
        assert (math.isnan(ours) and math.isnan(committed)) or abs(ours - committed) <= 1e-6, path
    else:
        assert ours == committed, path


def test_reference_cell_is_recollected_and_rescored_from_its_seeds(tmp_path):
    """Catches: collection that depends on anything but the recorded config and seeds (unseeded draws, batch
    composition, injection steps), and metrics that drift from the committed ones by more than 1e-6."""
    committed = json.loads(REFERENCE.read_text())
    config = BenchmarkConfig(**committed["config"])
    run_benchmark(config, tmp_path, progress=False)
    ours = export_task(RunStore(tmp_path), "cartpole")
    assert ours["episodes"] == committed["episodes"]  # seeds and episode bytes, exactly
    key = lambda row: (row["condition"], row["detector"])  # noqa: E731
    assert sorted(map(key, ours["rows"])) == sorted(map(key, committed["rows"]))
    by_key = {key(row): row for row in committed["rows"]}
    for row in ours["rows"]:
        _assert_close(row, by_key[key(row)], f"{key(row)}")


@pytest.mark.parametrize("record", RECORDS, ids=lambda p: str(p.relative_to(DATA)))
def test_committed_record_is_self_consistent(record):
    """Catches: a record whose config hash, policy hash or condition list was edited by hand or went stale."""
    data = json.loads(record.read_text())
    assert data["config_sha256"] == hashlib.sha256(json.dumps(data["config"], sort_keys=True).encode()).hexdigest()
    assert data["policy_sha256"] == shipped_policy_sha256(data["task"]), "policy re-shipped: rerun and re-export"
    assert {row["condition"] for row in data["rows"]} <= set(data["episodes"])
    assert "nominal-fit" in data["episodes"]


@pytest.mark.slow
@pytest.mark.parametrize("record", [r for r in RECORDS if "reference" not in r.parts], ids=lambda p: p.stem)
def test_full_protocol_cell_is_recollected_exactly(record):
    """Catches: a committed full-protocol record whose episodes cannot be reproduced from their seeds."""
    data = json.loads(record.read_text())
    config = BenchmarkConfig(**data["config"])
    condition = sorted(c for c in data["episodes"] if c not in ("nominal-fit", "nominal"))[0]
    policy, _ = resolve_policy(data["task"], config.policy)
    episodes, seeds = collect_episodes_for(config, data["task"], condition, policy)
    assert seeds == data["episodes"][condition]["seeds"]
    assert episodes_sha256(episodes) == data["episodes"][condition]["sha256"]
