"""The paper's Figs. 1-4 on docs/results.md: drawn from the committed records by docs-pages, checked by their data.

SVG bytes are not compared across machines (matplotlib's output changes with its version and fonts): each SVG holds
the SHA-256 of the series it was drawn from (torchrl_ood.apps.paper_figures.figure_stamp), and ``docs-pages --check``
fails when a figure's regenerated series differs from the one its committed SVG was drawn from."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

from torchrl_ood.apps import paper_figures
from torchrl_ood.apps.docs_pages import stale_pages
from torchrl_ood.benchmark import plots

DOCS = Path(__file__).resolve().parents[1] / "docs"
DATA = json.loads((DOCS / "data" / "results-figures.json").read_text())
SVGS = [f"img/results-fig{n}-{task}.svg" for n, task in sorted(DATA["figures"].items())]


def _figures_docs(tmp_path: Path) -> Path:
    """A docs directory holding only the figures block, its data, the records it reads and the committed SVGs."""
    docs = tmp_path / "docs"
    (docs / "data" / "benchmark").mkdir(parents=True)
    (docs / "img").mkdir()
    (docs / "page.md").write_text("<!-- BEGIN GENERATED results-figures -->\n<!-- END GENERATED results-figures -->\n")
    shutil.copy(DOCS / "data" / "results-figures.json", docs / "data")
    for task in set(DATA["figures"].values()):
        shutil.copy(DOCS / "data" / "benchmark" / f"{task}.json", docs / "data" / "benchmark")
    for svg in SVGS:
        shutil.copy(DOCS / svg, docs / svg)
    stale_pages(docs, write=True)  # the page's block; the committed SVGs stay as they are when current
    return docs


def test_committed_svgs_hold_the_stamp_of_their_data():
    """Catches: a figure SVG drawn by hand or from other data than the committed records give."""
    records = {t: json.loads((DOCS / "data" / "benchmark" / f"{t}.json").read_text()) for t in DATA["figures"].values()}
    for (number, task), svg in zip(sorted(DATA["figures"].items()), SVGS):
        figure = paper_figures.figure_series(int(number), records[task])
        assert paper_figures.figure_stamp(figure) in (DOCS / svg).read_text(), svg


def test_a_figure_drawn_from_the_wrong_condition_is_stale(tmp_path, monkeypatch):
    """Mutation seen to fail: Fig. 2 drawn from HalfCheetah's minor force instead of the severe one (the paper's
    setting): --check names both the page (its caption's numbers) and the SVG (its stamp)."""
    docs = _figures_docs(tmp_path)
    before = {svg: (docs / svg).read_bytes() for svg in SVGS}
    assert stale_pages(docs) == []
    monkeypatch.setattr(plots, "FIG2_CONDITION", "force-minor")
    assert sorted(p.name for p in stale_pages(docs)) == ["page.md", "results-fig2-halfcheetah.svg"]
    assert {svg: (docs / svg).read_bytes() for svg in SVGS} == before  # --check rewrites nothing


def test_a_redrawn_figure_is_byte_identical_and_undated(tmp_path):
    """Catches: an SVG that changes on every regeneration (random ids without a hash salt, a creation date)."""
    record = json.loads((DOCS / "data" / "benchmark" / "reacher.json").read_text())
    figure = paper_figures.figure_series(4, record)
    first = paper_figures.draw(4, figure, tmp_path / "a.svg").read_bytes()
    assert paper_figures.draw(4, figure, tmp_path / "b.svg").read_bytes() == first
    assert paper_figures.figure_stamp(figure).encode() in first and b"<dc:date>" not in first


def test_a_stale_svg_is_redrawn_by_write(tmp_path):
    """Catches: docs-pages leaving an SVG whose stamp is not its data's (a figure never regenerated)."""
    docs = _figures_docs(tmp_path)
    svg = docs / SVGS[2]
    svg.write_text("<svg>drawn from other data</svg>")
    assert [p.name for p in stale_pages(docs)] == [svg.name]
    assert [p.name for p in stale_pages(docs, write=True)] == [svg.name]
    assert stale_pages(docs) == [] and svg.read_text().startswith("<?xml")
