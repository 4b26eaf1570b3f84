"""Markdown tables of the alarm measurement (``docs/data/alarm.json``, written by ``docs/data/alarm/measure.py``).

Rows are per (task, policy, detector, cell): ``cell="nominal"`` rows hold the held-out false alarms
(``false_alarms`` of ``episodes``, Clopper-Pearson ``ci``); perturbed rows hold ``detected`` (share of episodes
whose first alarm is at or after the onset), ``median_delay`` (steps, over detected episodes), ``pre_onset``
(share of episodes alarmed before the onset: false alarms) and the cell's pooled ``auroc``.

Example:
    >>> rows = [dict(task="t", policy="shipped", detector="Residual", cell="nominal", false_alarms=1, episodes=40,
    ...              ci=[0.0, 0.13]),
    ...         dict(task="t", policy="shipped", detector="Residual", cell="f-severe", scenario="f", severity="severe",
    ...              episodes=20, detected=0.95, median_delay=2.0, pre_onset=0.0, auroc=0.99)]
    >>> print(render({"rows": rows, "suite": ["t"]}).splitlines()[5])
    | t | f | **95 %** · 2 · 0.99 | – | – |
    >>> rows[1]["auroc"] = 0.85
    >>> print(render({"rows": rows, "suite": ["t"], "config": {"false_alarm_rate": 0.01}}).splitlines()[-1])
    Aims of the Residual monitor, over the 1 severe cells measured here: detected in ≥ 90 % of episodes — missed on 0 of 1; AUROC ≥ 0.90 — missed on 1 of 1: t f (0.85); held-out nominal false alarms ≤ 1 % — exceeded on 1 of 1 (task, policy) pairs: t (1/40, interval 0–13 %).
"""
from __future__ import annotations

DETECTORS = ("Residual", "PEDM per-step", "PEDM + CUSUM")
HELD_OUT_FAULTS = {"custom_weak_actuator": "weak actuator (action × 0.5)", "custom_heavy_body": "heavy body (mass × 2)"}


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.0f} %"


def _cell(row: dict | None, aim: bool = True) -> str:
    if row is None:
        return "–"
    delay = "–" if row["median_delay"] is None else f"{row['median_delay']:.0f}"
    detected = _pct(row["detected"])
    if aim and row["detected"] >= 0.9:
        detected = f"**{detected}**"
    return f"{detected} · {delay} · {row['auroc']:.2f}"


def _index(rows: list[dict]) -> dict:
    return {(r["task"], r["policy"], r["detector"], r["cell"]): r for r in rows}


def _false_alarms(index: dict, task: str, policy: str, detector: str) -> str:
    row = index.get((task, policy, detector, "nominal"))
    if row is None:
        return "–"
    lo, hi = row["ci"]
    return f"{row['false_alarms']}/{row['episodes']} [{100 * lo:.0f}–{100 * hi:.0f} %]"


def _pairs(rows: list[dict], suite: bool, suite_tasks: list[str]) -> list[tuple[str, str]]:
    seen = dict.fromkeys((r["task"], r["policy"]) for r in rows)
    return [p for p in seen if (p[0] in suite_tasks and p[1] == "shipped") == suite]


def _severe_table(rows: list[dict], pairs: list[tuple[str, str]], index: dict) -> list[str]:
    lines = ["| task | scenario | " + " | ".join(DETECTORS) + " |", "|---|---|" + "---|" * len(DETECTORS)]
    for task, policy in pairs:
        label = task if policy == "shipped" else f"{task} ({policy})"
        lines.append(f"| {label} | *held-out nominal false alarms* | "
                     + " | ".join(_false_alarms(index, task, policy, d) for d in DETECTORS) + " |")
        cells = dict.fromkeys(r["cell"] for r in rows if (r["task"], r["policy"]) == (task, policy)
                              and r.get("severity") == "severe")
        for cell in cells:
            scenario = index[(task, policy, DETECTORS[0], cell)]["scenario"]
            scenario = HELD_OUT_FAULTS.get(scenario, scenario)
            lines.append(f"| {label} | {scenario} | "
                         + " | ".join(_cell(index.get((task, policy, d, cell))) for d in DETECTORS) + " |")
    return lines


def _minor_table(rows: list[dict], pairs: list[tuple[str, str]]) -> list[str]:
    lines = ["| task | " + " | ".join(DETECTORS) + " |", "|---|" + "---|" * len(DETECTORS)]
    for task, policy in pairs:
        means = []
        for d in DETECTORS:
            aurocs = [r["auroc"] for r in rows if (r["task"], r["policy"], r["detector"]) == (task, policy, d)
                      and r.get("severity") == "minor"]
            means.append("–" if not aurocs else f"{sum(aurocs) / len(aurocs):.2f}")
        if any(m != "–" for m in means):
            lines.append(f"| {task} | " + " | ".join(means) + " |")
    return lines


def _pre_onset(rows: list[dict]) -> list[str]:
    lines = ["| detector | pre-onset alarm share (all perturbed episodes) |", "|---|---|"]
    for d in DETECTORS:
        cells = [r for r in rows if r["detector"] == d and r["cell"] != "nominal"]
        total = sum(r["episodes"] for r in cells)
        pre = sum(r["pre_onset"] * r["episodes"] for r in cells)
        lines.append(f"| {d} | {_pct(pre / total if total else None)} of {total} |")
    return lines


#: the monitor's aims on every measured (task, policy): each severe cell detected in at least this share of its
#: episodes, with at least this pooled AUROC, and held-out nominal false alarms at most the calibration target
AIM_DETECTED = 0.9
AIM_AUROC = 0.9


def _aims(rows: list[dict], index: dict, target: float, detector: str = DETECTORS[0]) -> list[str]:
    """Where ``detector`` misses the aims, counted over every measured severe cell and (task, policy)."""
    def label(task, policy):
        return task if policy == "shipped" else f"{task} ({policy})"

    severe = [r for r in rows if r["detector"] == detector and r.get("severity") == "severe"]
    name = lambda r: f"{label(r['task'], r['policy'])} {HELD_OUT_FAULTS.get(r['scenario'], r['scenario'])}"  # noqa: E731
    low_detect = [f"{name(r)} ({_pct(r['detected'])})" for r in severe if r["detected"] < AIM_DETECTED]
    low_auroc = [f"{name(r)} ({r['auroc']:.2f})" for r in severe if r["auroc"] < AIM_AUROC]
    nominal = [r for r in rows if r["detector"] == detector and r["cell"] == "nominal"]
    over = [f"{label(r['task'], r['policy'])} ({r['false_alarms']}/{r['episodes']}, interval "
            f"{100 * r['ci'][0]:.0f}–{100 * r['ci'][1]:.0f} %)" for r in nominal
            if r["false_alarms"] > target * r["episodes"]]
    n = len(severe)
    return [f"Aims of the {detector} monitor, over the {n} severe cells measured here: detected in ≥ "
            f"{100 * AIM_DETECTED:.0f} % of episodes — missed on {len(low_detect)} of {n}"
            + (f": {', '.join(low_detect)}" if low_detect else "") + f"; AUROC ≥ {AIM_AUROC:.2f} — missed on "
            f"{len(low_auroc)} of {n}" + (f": {', '.join(low_auroc)}" if low_auroc else "")
            + f"; held-out nominal false alarms ≤ {100 * target:g} % — exceeded on {len(over)} of {len(nominal)} "
            "(task, policy) pairs" + (f": {', '.join(over)}" if over else "") + "."]


def render(data: dict) -> str:
    """The alarm tables: suite (severe, per scenario), minor-fault AUROC, held-out envs / faults / policies."""
    rows, suite = data["rows"], list(data.get("suite", []))
    index = _index(rows)
    out = ["Each cell: **detected** share (first alarm at or after the onset; bold where ≥ 90 %) · median delay "
           "(steps) · pooled AUROC. False alarms: held-out nominal episodes with any alarm, 95 % Clopper-Pearson "
           "interval; an alarm before the onset of a perturbed episode is counted under pre-onset.", "",
           *_severe_table(rows, _pairs(rows, True, suite), index)]
    minor = _minor_table(rows, _pairs(rows, True, suite))
    if len(minor) > 2:
        out += ["", "Minor scenarios, mean pooled AUROC:", "", *minor]
    held_out = _pairs(rows, False, suite)
    if held_out:
        out += ["", "Envs, faults and policies outside the suite (the design was settled on Reacher and these):", "",
                *_severe_table(rows, held_out, index)]
    out += ["", *_pre_onset(rows)]
    out += ["", *_aims(rows, index, data.get("config", {}).get("false_alarm_rate", 0.05))]
    return "\n".join(out) + "\n"
