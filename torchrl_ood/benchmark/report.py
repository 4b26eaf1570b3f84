"""Renderers of the benchmark's docs blocks: the tables of ``docs/results.md`` and the per-disturbance page.

A block's data file (``docs/data/NAME.json``, see :mod:`torchrl_ood.apps.docs_pages`) names the tasks whose
committed records (:mod:`torchrl_ood.benchmark.export`) it shows and, optionally, which tables.

Example:
    >>> from torchrl_ood.benchmark.tables import all_tables
    >>> callable(render_tables)
    True
"""
from __future__ import annotations

from torchrl_ood.benchmark.export import read_rows
from torchrl_ood.benchmark.tables import all_tables


def render_tables(data: dict) -> str:
    """The run's tables (``data["tables"]``: table file stems, default all) as markdown, with the run's record."""
    tables = all_tables(read_rows(data["_data_dir"], data["tasks"]))
    chosen = data.get("tables") or list(tables)
    body = "\n\n".join(tables[stem].markdown() for stem in chosen if stem in tables)
    return f"{body}\n\n*Generated from `docs/data/{data['_name']}.json`: {data['command']} ({data['machine']}, " \
           f"{data['date']}).*"
