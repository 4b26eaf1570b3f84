"""Guarded runs compared on the same episodes: a ``fallback-eval`` run under another rule (``--mode``,
``--hand-back``), or with another fallback in the robust one's place (``data["variant"]`` says which), against
the latch of ``docs/data/fallback-results.json``, row by row.

Both runs fit the same monitor (the same seeds and budgets, so the same threshold) and run the same evaluation
seeds, so each row pairs the two rules episode by episode: the mean return difference with its 95 % Student-t
interval and the episodes unsafe under one rule only, with the exact McNemar p-value. A renderer for
``docs-pages`` (:func:`render_switching`).

Example:
    >>> ep = lambda seed, ret, unsafe: {"seed": seed, "return": ret, "unsafe_at": unsafe}
    >>> latch = {"scenario": "force", "conditions": {"guarded:robust": [ep(0, 90.0, 50), ep(1, 100.0, -1)]}}
    >>> other = {"scenario": "force", "conditions": {"guarded:robust": [ep(0, 100.0, -1), ep(1, 100.0, -1)]}}
    >>> compare_rows(latch, other)["return_diff"], compare_rows(latch, other)["only_latch"]
    (5.0, 1)
"""
from __future__ import annotations

import json
from pathlib import Path
from statistics import mean

from torchrl_ood.apps.fallback_report import GUARDED, paired, switching_text

__all__ = ["compare_rows", "render_switching"]


def compare_rows(latch: dict, other: dict) -> dict:
    """:func:`~torchrl_ood.apps.fallback_report.paired` of ``guarded:robust`` in two runs' rows of one scenario (the
    same seeds required), with each run's mean return and unsafe share."""
    a, b = latch["conditions"][GUARDED], other["conditions"][GUARDED]
    try:
        c = paired(a, b)
    except ValueError:
        raise ValueError(f"{latch['scenario']}: the two runs did not evaluate the same seeds") from None
    return {**c, "only_latch": c["only_a"], "only_other": c["only_b"],
            "latch_return": mean(x["return"] for x in a), "other_return": mean(y["return"] for y in b),
            "latch_unsafe": mean(x["unsafe_at"] >= 0 for x in a), "other_unsafe": mean(y["unsafe_at"] >= 0 for y in b)}


def render_switching(data: dict) -> str:
    """The comparison table per task of ``data`` against the latch run of ``fallback-results.json``."""
    latch_runs = {t["task"]: t for t in json.loads((Path(data["_data_dir"]) / "fallback-results.json").read_text())
                  ["tasks"]}
    lines = []
    for res in data["tasks"]:
        cfg, latch = res["config"], latch_runs[res["task"]]
        what = data.get("variant") or f"guarded by the robust fallback under {switching_text(cfg)}"
        lines += [f"**{res['task']}**, `{res['command']}` ({res['date']}, {res['wall_s'] / 60:.1f} min, load "
                  f"{res['load_average'][0]:.1f} → {res['load_average'][1]:.1f}): {what}, against the committed "
                  f"latch run, {cfg['episodes']} episodes per row on the same seeds.", "",
                  "| scenario | committed: guarded return, unsafe | this run: guarded return, unsafe | return difference "
                  "[95 %] | unsafe only committed / only this run (McNemar p) | fallback alone: committed / this run |",
                  "|---|---|---|---|---|---|"]
        rows = {row["scenario"]: row for row in latch["rows"]}
        for row in res["rows"]:
            c = compare_rows(rows[row["scenario"]], row)
            alone = " / ".join(_alone(r["conditions"]["robust"]) for r in (rows[row["scenario"]], row))
            lines.append(f"| {row['scenario']} | {c['latch_return']:.1f}, {100 * c['latch_unsafe']:.0f} % | "
                         f"{c['other_return']:.1f}, {100 * c['other_unsafe']:.0f} % | {c['return_diff']:+.1f} "
                         f"[{c['return_diff'] - c['return_ci']:+.1f}, {c['return_diff'] + c['return_ci']:+.1f}] | "
                         f"{c['only_latch']} / {c['only_other']} (p = {c['p']:.2f}) | {alone} |")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _alone(records: list[dict]) -> str:
    return f"{mean(r['return'] for r in records):.1f}, {100 * mean(r['unsafe_at'] >= 0 for r in records):.0f} %"
