"""Generated docs blocks equal their regeneration from the committed result data (docs/data/)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from torchrl_ood.apps.docs_pages import REQUIRED_FIELDS, StaleDocsError, stale_pages
from torchrl_ood.cli import main
from torchrl_ood.trainers.loader import policy_sha256

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_committed_pages_equal_their_regeneration():
    """Catches: a number typed into a generated block, or a data file updated without regenerating its page."""
    assert [p.name for p in stale_pages(DOCS)] == []


def test_every_data_file_records_its_run():
    """Catches: a result file without the command, machine, date, config, seeds or policy hashes of its run."""
    for path in sorted((DOCS / "data").glob("*.json")) if (DOCS / "data").is_dir() else []:
        data = json.loads(path.read_text())
        if "renderer" in data:
            assert not [f for f in REQUIRED_FIELDS if f not in data], path


def _fake_docs(tmp_path: Path, policies: dict) -> Path:
    docs = tmp_path / "docs"
    (docs / "data").mkdir(parents=True)
    (docs / "page.md").write_text("intro\n<!-- BEGIN GENERATED t -->\nstale\n<!-- END GENERATED t -->\nend\n")
    run = dict(command="c", machine="m", date="d", config={}, seeds=[0], policies=policies, rows=[1, 2],
               renderer="json:dumps")
    (docs / "data" / "t.json").write_text(json.dumps(run))
    return docs


def test_check_reports_and_write_mends_a_stale_block(tmp_path):
    """Catches: --check passing on a page whose block differs from its data, or a rewrite touching text outside it."""
    docs = _fake_docs(tmp_path, {})
    assert main(["docs-pages", "--docs", str(docs), "--check"]) == 1
    assert "stale" in (docs / "page.md").read_text()
    assert main(["docs-pages", "--docs", str(docs)]) == 0
    text = (docs / "page.md").read_text()
    assert text.startswith("intro\n") and text.endswith("end\n") and '"rows": [1, 2]' in text
    assert main(["docs-pages", "--docs", str(docs), "--check"]) == 0


def test_a_block_made_with_a_policy_no_longer_shipped_is_refused(tmp_path):
    """Catches: a re-shipped policy whose dependent pages were not regenerated (hash check skipped)."""
    shipped = policy_sha256("cartpole")
    assert shipped is not None
    assert stale_pages(_fake_docs(tmp_path / "a", {"cartpole": shipped}), write=True)
    with pytest.raises(StaleDocsError, match="cartpole"):
        stale_pages(_fake_docs(tmp_path / "b", {"cartpole": "0" * 64}))


def test_a_data_file_without_its_run_record_is_refused(tmp_path):
    """Catches: a generated block whose data does not say which command, machine and seeds produced it."""
    docs = _fake_docs(tmp_path, {})
    data = json.loads((docs / "data" / "t.json").read_text())
    del data["seeds"]
    (docs / "data" / "t.json").write_text(json.dumps(data))
    with pytest.raises(StaleDocsError, match="seeds"):
        stale_pages(docs)
    shutil.rmtree(docs / "data")
    with pytest.raises(StaleDocsError, match="no data file"):
        stale_pages(docs)
