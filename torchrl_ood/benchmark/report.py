"""Renderers of the benchmark's docs blocks: the tables of ``docs/results.md`` and the per-disturbance page, and the
calibrated alarms against the alarm issue's aims.

A block's data file (``docs/data/NAME.json``, see :mod:`torchrl_ood.apps.docs_pages`) names the tasks whose
committed records (:mod:`torchrl_ood.benchmark.export`) it shows and, optionally, which tables.

Example:
    >>> from torchrl_ood.benchmark.tables import all_tables
    >>> callable(render_tables)
    True
"""
from __future__ import annotations

from torchrl_ood.benchmark.export import read_rows
from torchrl_ood.benchmark.panel_visibility import VISIBLE
from torchrl_ood.benchmark.tables import all_tables


def render_tables(data: dict) -> str:
    """The run's tables (``data["tables"]``: table file stems, default all) as markdown, with the run's record."""
    tables = all_tables(read_rows(data["_data_dir"], data["tasks"]))
    chosen = data.get("tables") or list(tables)
    body = "\n\n".join(tables[stem].markdown() for stem in chosen if stem in tables)
    return f"{body}\n\n*Generated from `docs/data/{data['_name']}.json`: {data['command']} ({data['machine']}, " \
           f"{data['date']}).*"


def alarm_aims(rows: list[dict], detector: str = "monitor", rate: float = 0.05) -> list[str]:
    """One line per aim of the calibrated alarm ``detector`` on the records' rows: every visible severe cell
    (oracle visibility ≥ :data:`~torchrl_ood.benchmark.panel_visibility.VISIBLE`) detected in ≥ 90 % of episodes and
    at AUROC ≥ 0.90; the minor cells' mean AUROC ≥ 0.70 per task; held-out false alarms within ``rate`` + sampling
    (the 95 % interval reaching ``rate``). Each line says where the aim is missed, by how much.

    Example:
        >>> rows = [dict(kind="alarm", detector="monitor", task="t", scenario="nominal", severity=None,
        ...              false_alarms=17, episodes=100, ci=[0.10, 0.26]),
        ...         dict(kind="alarm", detector="monitor", task="t", scenario="force", severity="severe",
        ...              magnitude=None, detected=0.75, auroc=0.98),
        ...         dict(kind="visibility", task="t", scenario="force", severity="severe", visibility=1.0)]
        >>> alarm_aims(rows)[0]
        'visible severe cells detected in ≥ 90 % of episodes: missed on 1 of 1 cells: t force (75 %)'
        >>> alarm_aims(rows)[3]
        'held-out false alarms ≤ 5 % + sampling: exceeded on 1 of 1 tasks: t (17/100, interval 10–26 %)'
    """
    own = [r for r in rows if r.get("kind") == "alarm" and r["detector"] == detector and r.get("magnitude") is None]
    seen = {(r["task"], r["scenario"], r["severity"]): r["visibility"] for r in rows if r.get("kind") == "visibility"}
    severe = [r for r in own if r["severity"] == "severe" and (seen.get((r["task"], r["scenario"], "severe")) or 0)
              >= VISIBLE]
    minor = {}
    for r in own:
        if r["severity"] == "minor":
            minor.setdefault(r["task"], []).append(r["auroc"])
    nominal = [r for r in own if r["scenario"] == "nominal"]

    def line(aim, misses, total, what="cells", verb="missed"):
        return f"{aim}: " + (f"met on all {total} {what}" if not misses else
                             f"{verb} on {len(misses)} of {total} {what}: {', '.join(misses)}")
    low = [f"{r['task']} {r['scenario']} ({100 * r['detected']:.0f} %)" for r in severe if r["detected"] < 0.9]
    weak = [f"{r['task']} {r['scenario']} ({r['auroc']:.2f})" for r in severe if r["auroc"] < 0.9]
    tasks = [f"{t} ({sum(a) / len(a):.2f})" for t, a in minor.items() if sum(a) / len(a) < 0.7]
    over = [f"{r['task']} ({r['false_alarms']}/{r['episodes']}, interval "
            f"{100 * r['ci'][0]:.0f}–{100 * r['ci'][1]:.0f} %)" for r in nominal if r["ci"][0] > rate]
    return [line("visible severe cells detected in ≥ 90 % of episodes", low, len(severe)),
             line("visible severe cells at AUROC ≥ 0.90", weak, len(severe)),
             line("minor cells' mean AUROC ≥ 0.70 per task", tasks, len(minor), "tasks"),
             line(f"held-out false alarms ≤ {100 * rate:g} % + sampling", over, len(nominal), "tasks", "exceeded")]


def render_alarms(data: dict) -> str:
    """The calibrated-alarm table of the records (``data["tasks"]``) and the package default's aims under it."""
    rows = read_rows(data["_data_dir"], data["tasks"])
    table = all_tables(rows)["calibrated_alarms"].markdown()
    aims = "\n".join(f"- {text}" for text in alarm_aims(rows))
    counts = data["config"]["calibration_episodes"]
    sizes = ", ".join(f"{t} {n}" for t, n in counts.items()) if isinstance(counts, dict) else str(counts)
    return f"{table}\n\nNominal calibration episodes per task (half standardise, half set the threshold): {sizes}." \
           f"\n\nThe aims of the package default (`monitor`), over the tasks above:\n\n{aims}\n\n" \
           f"*Generated from `docs/data/{data['_name']}.json` and the records it names: {data['command']} " \
           f"({data['machine']}, {data['date']}).*"


def render_visibility(data: dict) -> str:
    """The visibility oracle's rows of the records (``data["tasks"]``): per task and scenario cell, the share of
    post-onset steps the fault moves beyond the run's PEDM residual spread, the median scaled effect, and whether
    the cell counts as visible (share ≥ :data:`~torchrl_ood.benchmark.panel_visibility.VISIBLE`).

    Example:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> d = Path(tempfile.mkdtemp()); (d / "benchmark").mkdir()
        >>> row = dict(kind="visibility", task="t", condition="force-severe", scenario="force", severity="severe",
        ...            visibility=0.2, scaled_effect=0.9, episodes=5)
        >>> _ = (d / "benchmark" / "t.json").write_text(json.dumps({"rows": [row], "policy_sha256": "x"}))
        >>> render_visibility({"tasks": ["t"], "_data_dir": str(d), "_name": "v", "command": "c"}).splitlines()[2]
        '| t | force | severe | 20 % | 0.9 | below the rule (< 50 % of steps) |'
    """
    rows = [r for r in read_rows(data["_data_dir"], data["tasks"]) if r.get("kind") == "visibility"]
    lines = ["| task | scenario | severity | post-onset steps beyond the spread | median scaled effect | |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        below = f"below the rule (< {100 * VISIBLE:.0f} % of steps)"
        verdict = "visible" if (r["visibility"] or 0) >= VISIBLE else below
        share = "–" if r["visibility"] is None else f"{100 * r['visibility']:.0f} %"
        effect = "–" if r["scaled_effect"] is None else f"{r['scaled_effect']:.1f}"
        lines.append(f"| {r['task']} | {r['scenario']} | {r['severity']} | {share} | {effect} | {verdict} |")
    return "\n".join(lines) + f"\n\n*Generated from `docs/data/{data['_name']}.json` and the records it names: " \
                              f"{data['command']}.*"


def render_recalibration(data: dict) -> str:
    """``fit_monitor`` recalibrated on many disjoint calibration sets (``docs/data/benchmark/recalibrate.py``): per
    calibration mode, the held-out false-alarm rates across sets and the share of sets above the target, beside
    the share the order statistic's Beta law predicts with the held-out set's own sampling.

    Example:
        >>> row = dict(mode="m", threshold_episodes=50, rank=49, mean_rate=0.05, min_rate=0.0, max_rate=0.1,
        ...            exceed=12, sets=40, exceed_ci=[0.17, 0.46], predicted_exceed=0.26)
        >>> data = dict(rows=[row], config=dict(task="t", false_alarm_rate=0.05, sets=40, per_set=100, held_out=1000),
        ...             command="c", machine="m", date="d", _name="r")
        >>> render_recalibration(data).splitlines()[2]
        '| m | 49 of 50 | 5.0 % | 0.0–10.0 % | 12/40 (17–46 %) | 26 % |'
    """
    config = data["config"]
    lines = ["| mode | threshold (rank of threshold episodes) | mean held-out rate | range over sets | "
             f"sets above {100 * config['false_alarm_rate']:g} % (95 % interval) | predicted |",
             "|---|---|---|---|---|---|"]
    for r in data["rows"]:
        lines.append(f"| {r['mode']} | {r['rank']} of {r['threshold_episodes']} | {100 * r['mean_rate']:.1f} % | "
                     f"{100 * r['min_rate']:.1f}–{100 * r['max_rate']:.1f} % | {r['exceed']}/{r['sets']} "
                     f"({100 * r['exceed_ci'][0]:.0f}–{100 * r['exceed_ci'][1]:.0f} %) | "
                     f"{100 * r['predicted_exceed']:.0f} % |")
    return "\n".join(lines) + (
        f"\n\n{config['task']}, {config['sets']} disjoint sets of "
        f"{config['per_set']} calibration episodes, each monitor judged on the same {config['held_out']} held-out "
        "nominal episodes. *Predicted*: the share of sets above the target if the rate follows the order "
        "statistic's Beta law and the held-out count is Binomial on top of it (so a figure within sampling of it "
        f"is what the guarantee promises).\n\n*Generated from `docs/data/{data['_name']}.json`: {data['command']} "
        f"({data['machine']}, {data['date']}).*")


def render_candidate(data: dict) -> str:
    """A monitor candidate's calibrated-alarm cells beside the default's on the same stored episodes (``data["rows"]``:
    per task and condition a ``v3`` and a ``v4`` dict of detected, median_delay, auroc, and for ``nominal``
    false_alarms of episodes): the cells where the detected share moves by 5 points or more, then per task the mean
    detected share over its cells and the held-out false alarms of each.

    Example:
        >>> rows = [dict(task="t", condition="force-minor", v3=dict(detected=0.9, auroc=0.99),
        ...              v4=dict(detected=0.7, auroc=0.98)),
        ...         dict(task="t", condition="nominal", v3=dict(false_alarms=2, episodes=100),
        ...              v4=dict(false_alarms=3, episodes=100))]
        >>> render_candidate(dict(rows=rows, command="c")).splitlines()[2]
        '| t | force-minor | 90 % | 70 % | −20 | 0.99 | 0.98 |'
    """
    cells = [r for r in data["rows"] if r["condition"] != "nominal" and r["v3"].get("detected") is not None]
    moved = [r for r in cells if abs(r["v4"]["detected"] - r["v3"]["detected"]) >= 0.05]
    out = ["| task | scenario | detected, v3 (default) | detected, v4 | points | AUROC, v3 | AUROC, v4 |",
           "|---|---|---|---|---|---|---|"]
    for r in moved:
        a, b = r["v3"], r["v4"]
        points = f"{round(100 * (b['detected'] - a['detected'])):+d}".replace("-", "−")
        out.append(f"| {r['task']} | {r['condition']} | {100 * a['detected']:.0f} % | {100 * b['detected']:.0f} % | "
                   f"{points} | {a['auroc']:.2f} | {b['auroc']:.2f} |")
    out += ["", "| task | cells | mean detected, v3 | mean detected, v4 | held-out false alarms, v3 | v4 |",
            "|---|---|---|---|---|---|"]
    for task in dict.fromkeys(r["task"] for r in data["rows"]):
        own = [r for r in cells if r["task"] == task]
        nominal = next((r for r in data["rows"] if r["task"] == task and r["condition"] == "nominal"), None)
        alarms = [f"{nominal[v]['false_alarms']}/{nominal[v]['episodes']}" if nominal else "–" for v in ("v3", "v4")]
        means = [f"{100 * sum(r[v]['detected'] for r in own) / len(own):.0f} %" for v in ("v3", "v4")]
        out.append(f"| {task} | {len(own)} | {means[0]} | {means[1]} | {alarms[0]} | {alarms[1]} |")
    return "\n".join(out) + f"\n\n*Generated from `docs/data/{data.get('_name', 'NAME')}.json`: {data['command']}.*"
