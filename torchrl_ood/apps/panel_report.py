"""Markdown of the generalisation panel (``docs/data/panel.json``, written by ``torchrl-ood panel --export``).

Rows are per (env, policy, detector, cell): ``cell="nominal"`` rows hold the held-out false alarms
(``false_alarms`` of ``episodes``, Clopper-Pearson ``ci``); fault rows hold ``half`` (design / report),
``episodes``, ``detected``, ``median_delay``, ``pre_onset`` and ``auroc``. The page shows the report half as one
table (a cell: detected share · median delay · AUROC per detector) with a per-env summary (mean detected share
over the env's report cells, held-out false alarms pooled over its policies with their interval), then the design
half, labelled.

Example:
    >>> key = dict(env="e", policy="random-0", detector="d")
    >>> rows = [dict(key, cell="nominal", false_alarms=1, episodes=20, ci=[0.0013, 0.2487]),
    ...         dict(key, cell="push", half="report", episodes=10, detected=0.8, median_delay=3.0, auroc=0.91)]
    >>> page = render({"rows": rows, "detectors": ["d"], "split": {"seed": 26, "rule": "r"}, "config": {}})
    >>> [line for line in page.splitlines() if line.startswith("| e |")]
    ['| e | random-0 | push | 80 % · 3 · 0.91 |', '| e | 80 % | 1/20 (0–25 %) |']
"""
from __future__ import annotations

from torchrl_ood.metrics import clopper_pearson


def _cell(row: dict | None) -> str:
    if row is None:
        return "–"
    if not row.get("episodes"):
        return "no episode reached the onset"
    delay = "–" if row.get("median_delay") is None else f"{row['median_delay']:.0f}"
    auroc = "–" if row.get("auroc") is None else f"{row['auroc']:.2f}"
    return f"{100 * row['detected']:.0f} % · {delay} · {auroc}"


def _fault_table(rows: list[dict], detectors: list[str], half: str) -> list[str]:
    index = {(r["env"], r["policy"], r["cell"], r["detector"]): r for r in rows if r.get("half") == half}
    cells = sorted({k[:3] for k in index})
    out = ["| env | policy | fault | " + " | ".join(detectors) + " |", "|---|---|---|" + "---|" * len(detectors)]
    out += [f"| {e} | {p} | {f} | " + " | ".join(_cell(index.get((e, p, f, d))) for d in detectors) + " |"
            for e, p, f in cells]
    return out


def _summary(rows: list[dict], detectors: list[str], half: str) -> list[str]:
    envs = sorted({r["env"] for r in rows if r.get("half") == half})
    out = ["| env | " + " | ".join(f"{d}: mean detected | {d}: held-out false alarms" for d in detectors) + " |",
           "|---|" + "---|---|" * len(detectors)]
    for env in envs:
        parts = []
        for d in detectors:
            faults = [r["detected"] for r in rows if r["env"] == env and r["detector"] == d and r.get("half") == half
                      and r.get("episodes")]
            nominal = [r for r in rows if r["env"] == env and r["detector"] == d and r["cell"] == "nominal"]
            k, n = sum(r["false_alarms"] for r in nominal), sum(r["episodes"] for r in nominal)
            low, high = clopper_pearson(k, n) if n else (0.0, 0.0)
            parts.append(f"{100 * sum(faults) / len(faults):.0f} %" if faults else "–")
            parts.append(f"{k}/{n} ({100 * low:.0f}–{100 * high:.0f} %)" if n else "–")
        out.append(f"| {env} | " + " | ".join(parts) + " |")
    return out


def render(data: dict) -> str:
    """The panel's generated block: report half (table + per-env summary), then the design half, labelled."""
    rows, detectors = data["rows"], list(data["detectors"])
    c, s = data["config"], data["split"]
    head = [f"Per-episode false-alarm budget {100 * c.get('rate', 0.05):g} % for every detector; a cell reads "
            "detected share (first alarm at or after the onset) · median delay (steps, over detected episodes) · "
            "pooled AUROC. Split seed {seed}: {rule}.".format(**s), ""]
    body = ["### Report half", "", *_fault_table(rows, detectors, "report"), "",
            "Per env (report half): mean detected share over its fault cells; held-out nominal false alarms pooled "
            "over its policies (Clopper-Pearson 95 % interval).", "", *_summary(rows, detectors, "report"), "",
            "### Design half (used to tune methods; not evidence of generalisation)", "",
            *_fault_table(rows, detectors, "design"), "", *_summary(rows, detectors, "design")]
    return "\n".join(head + body)


def render_design_choice(data: dict) -> str:
    """The alarm redesign's candidates on the panel's design half (``docs/data/alarm-design.json``, written by
    ``docs/data/panel/variants.py``): one row per detector, the chosen default in bold.

    Example:
        >>> row = dict(detector="v2 all", options={}, cells=2, mean_detected=0.75, below_half=1, median_delay=2.0,
        ...            false_alarms=[1, 40])
        >>> render_design_choice({"rows": [row], "default": "v2 all", "config": {"pairs": 3}}).splitlines()[2]
        '| **v2 all** (the default) | – | 2 | 75 % | 1 | 2 | 1/40 (0–13 %) |'
    """
    lines = ["| detector | options | cells | mean detected | cells below 50 % | median delay | held-out false alarms |",
             "|---|---|---|---|---|---|---|"]
    for row in data["rows"]:
        name = f"**{row['detector']}** (the default)" if row["detector"] == data["default"] else row["detector"]
        options = ", ".join(f"{k}={'+'.join(str(x) for x in v)}" for k, v in row["options"].items()) or "–"
        k, n = row["false_alarms"]
        lo, hi = clopper_pearson(k, n)
        delay = "–" if row["median_delay"] is None else f"{row['median_delay']:g}"
        lines.append(f"| {name} | {options} | {row['cells']} | {100 * row['mean_detected']:.0f} % | "
                     f"{row['below_half']} | {delay} | {k}/{n} ({100 * lo:.0f}–{100 * hi:.0f} %) |")
    return "\n".join(lines) + f"\n\n{data['config']['pairs']} (env, policy) pairs of the design half."
