"""The Detector speed page's generated blocks, from ``bench-detector`` records: one record's tables, aims and what
each per-step aim leaves a scorer (:func:`render`), and several records side by side (:func:`render_runs`).

Example:
    >>> from torchrl_ood.apps.performance_page import scorer_budgets
    >>> online = [{"configuration": "plain", "sub-envs": 8, "ms per step": 2.0},
    ...           {"configuration": "c", "sub-envs": 8, "added ms per step": 0.6}]
    >>> record = {"online": online, "scorers": {"rows": []},
    ...           "aims": [{"figure": "f", "configuration": "c", "sub-envs": 8, "target": 1.15, "floor": 1.10}]}
    >>> [round(b[k], 3) for b in scorer_budgets(record) for k in ("left ms", "added ms")]
    [0.1, 0.6]
"""
from __future__ import annotations

import json
from pathlib import Path


def scorer_budgets(data: dict) -> list[dict]:
    """For each per-step aim of a record that has a floor: what its target leaves a scorer after that floor, in ms
    per step (an added-ms aim: target - floor; a ratio aim on sub-envs: (target - floor) x the plain batched
    step), beside what the detector added (``added ms``, in the same unit) and its scorer alone, warm, in ms
    (``warm ms``: the record's scorers table, one transition, so single-env aims only; else None)."""
    rows = {(r["configuration"], r["sub-envs"]): r for r in data["online"]}
    warm = {r["call"]: r["warm us"] / 1e3 for r in data["scorers"]["rows"]}
    budgets = []
    for aim in data["aims"]:
        if aim.get("configuration") is None or aim["floor"] is None:
            continue
        single = aim["sub-envs"] == 1
        scale = 1.0 if single else rows["plain", aim["sub-envs"]]["ms per step"]  # a ratio's excess, in ms
        budgets.append({"figure": aim["figure"], "left ms": (aim["target"] - aim["floor"]) * scale,
                        "added ms": rows[aim["configuration"], aim["sub-envs"]]["added ms per step"],
                        "warm ms": warm.get(aim["configuration"]) if single else None})
    return budgets


def _budget_lines(data: dict) -> list[str]:
    lines = ["", "What each per-step aim leaves a scorer after the floor of the same run (ms per step; a ratio aim's "
             "in ms of the plain batched step), beside what the detector added and its scorer alone, warm, from the "
             "table above:", "",
             "| aim | left after the floor | added | the scorer alone, warm |", "|---|---|---|---|"]
    lines += [f"| {b['figure']} | {b['left ms']:.3f} | {b['added ms']:.3f} | "
              f"{'–' if b['warm ms'] is None else format(b['warm ms'], '.3f')} |" for b in scorer_budgets(data)]
    return lines


def render(data: dict) -> str:
    """The generated block of one ``bench-detector`` record: the online table, the scorers alone, the scoring /
    training figures, the aims and :func:`scorer_budgets`."""
    lines = [f"Run of {data['date']}: `{data['command']}`. Machine: {data['machine']}. Online: "
             f"`env.rollout` of {data['config']['task']} with the {data['config']['policy']}, "
             f"{data['config']['clock (online)']} of every step of {data['config']['repetitions']} repetitions, the "
             "configurations alternating within each repetition: the median step, the median of the paired "
             "per-step differences to the plain rollout (added) and the mean step.",
             "", "| configuration | sub-envs | ms per step | ratio to plain | added ms per step | mean ms per step |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r['configuration']} | {r['sub-envs']} | {r['ms per step']:.3f} | {r['ratio']:.2f} | "
              f"{r['added ms per step']:+.3f} | {r['mean ms per step']:.3f} |" for r in data["online"]]
    cold = data["scorers"]
    lines += ["", "The default CPU step scorers alone, one call on one transition (thread CPU µs, median of "
              f"{cold['repetitions']}): warm, back to back; cold, each call right after a read of "
              f"{cold['evicted MB']:.0f} MB (twice the CPU's largest cache, at least 64 MB) that evicts the caches, "
              "as the env's step and the policy do in part between two calls in a rollout.", "",
              "| call | warm µs | cold µs |", "|---|---|---|"]
    lines += [f"| {r['call']} | {r['warm us']:.1f} | {r['cold us']:.1f} |" for r in cold["rows"]]
    s, t = data["scoring"], data["training"]
    lines += ["", f"Batched scoring (N = 4096, 5 × 4 × 200, K = 200): {s['scoring transitions/s'] / 1e3:.1f}k "
              f"transitions/s, {s['share of matmul rate']:.1%} of this CPU's fp32 matmul rate measured in the same run "
              f"({s['fp32 matmul GFLOP/s']:.0f} GFLOP/s); a naive scorer drawing fresh normals per transition "
              f"{s['naive scorer transitions/s'] / 1e3:.1f}k/s ({s['speed-up vs naive']:.1f} ×). Ensemble training, "
              f"batch 256 per member, both with `Adam(fused=True)`: batched {t['batched ensemble steps/s']:.1f} "
              f"steps/s, a loop over 5 separate MLPs {t['member loop steps/s']:.1f} steps/s "
              f"({t['training speed-up']:.2f} ×).", "",
              "| aim | measured | target | floor (same run) | |", "|---|---|---|---|---|"]
    lines += [f"| {a['figure']} | {a['value']:.4g} | {a['op']} {a['target']:g} | {_floor_text(a)} | "
              f"{'met' if a['met'] else '**NOT met**'} |" for a in data["aims"]]
    return "\n".join(lines + _budget_lines(data)) + "\n"


def _floor_text(aim: dict) -> str:
    """The aim's floor column: the floor in the aim's own unit (added ms, or a ratio), and whether the target lies
    below it (no transform writing the same entries could meet it in that run)."""
    below = aim.get("floor")
    if below is None:
        return "–"
    return f"{below:.4g}" + (" (target below it)" if aim["target"] < below else "")


def _cell(record: dict, row: dict) -> str:
    """One figure of ``record`` as ``row`` names it: an online row's field (``configuration``, ``sub-envs``,
    ``field``) or a field of a section (``section``, ``field``), in ``row["format"]``; "—" where the record has
    none (an older record without that row)."""
    if "section" in row:
        value = record.get(row["section"], {}).get(row["field"])
    else:
        value = next((r[row["field"]] for r in record["online"]
                      if r["configuration"] == row["configuration"] and r["sub-envs"] == row["sub-envs"]), None)
    return "—" if value is None else format(value, row["format"])


def render_runs(data: dict) -> str:
    """Several ``bench-detector`` records side by side: ``data["config"]["records"]`` (files under the data
    directory, oldest first), one column each headed by its date, one line per ``data["config"]["rows"]`` entry
    (its ``row`` label, what :func:`_cell` reads, and its ``target``)."""
    records = [json.loads((Path(data["_data_dir"]) / name).read_text()) for name in data["config"]["records"]]
    lines = ["| row | " + " | ".join(r["date"] for r in records) + " | target |",
             "|---|" + "---|" * len(records) + "---|"]
    lines += [f"| {row['row']} | " + " | ".join(_cell(r, row) for r in records) + f" | {row.get('target', '—')} |"
              for row in data["config"]["rows"]]
    return "\n".join(lines) + "\n"
