"""Tables shaped like the paper's (1, 2: AUROC per severity; 3: sensor noise; 4: scoring; 5: F1 per threshold
rule; 7: per disturbance), with the paper's values beside ours, plus an alarm table; CSV and Markdown. Cells of
the calibrated alarms (``"kind": "alarm"``) have their own table (:func:`calibrated_alarm_table`), with the
visibility oracle's rows (``"kind": "visibility"``) beside them; the paper's tables leave both out.

Averages are means over the run's scenarios (the paper averages its five disturbances, action offset included);
``—`` marks a value the paper (or the run) does not have.

Example:
    >>> from torchrl_ood.benchmark.tables import Table
    >>> print(Table("T", ["a", "b"], [["x", 0.5]]).markdown())
    **T**
    <BLANKLINE>
    | a | b |
    | --- | --- |
    | x | 0.50 |
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass

import numpy as np

from torchrl_ood.benchmark import paper
from torchrl_ood.benchmark.registry import ALARMS
from torchrl_ood.envs.scenarios import SEMANTIC_SCENARIOS, SENSOR_SCENARIOS

SCORING_ROWS = (("PEDM-var", "PEDM-var"), ("PEDM-pdf", "PEDM-pdf"), ("PEDM-cdf", "PEDM-cdf"), ("PEDM", "PEDM-samp."))
RULE_ROWS = (("max", "agg-max"), ("k_max", "agg-max·1.5"), ("mean", "agg-mean"))


@dataclass
class Table:
    """A titled table: ``header`` names, ``rows`` of values (str, float, None).

    Example:
        >>> from torchrl_ood.benchmark.tables import Table
        >>> Table("AUROC", ["detector", "cartpole"], [["PEDM", 0.956]]).csv().splitlines()
        ['detector,cartpole', 'PEDM,0.956']
    """

    title: str
    header: list
    rows: list

    def csv(self) -> str:
        out = io.StringIO()
        writer = csv.writer(out)
        writer.writerow(self.header)
        writer.writerows([["" if v is None else v for v in row] for row in self.rows])
        return out.getvalue()

    def markdown(self) -> str:
        lines = [f"**{self.title}**", "", "| " + " | ".join(self.header) + " |",
                 "| " + " | ".join("---" for _ in self.header) + " |"]
        lines += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in self.rows]
        return "\n".join(lines)


def _fmt(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    if isinstance(value, float):
        return f"{value:.2f}"
    return str(value)


def _mean(values) -> float | None:
    values = [v for v in values if v is not None and not math.isnan(v)]
    return float(np.mean(values)) if values else None


def _select(cells, task=None, detector=None, severity=None, scenarios=None):
    return [c for c in cells if (task is None or c["task"] == task) and (detector is None or c["detector"] == detector)
            and (severity is None or c["severity"] == severity) and c.get("magnitude") is None
            and (scenarios is None or c["scenario"] in scenarios)]


def _tasks(cells, scenarios) -> list[str]:
    return list(dict.fromkeys(c["task"] for c in cells if c["scenario"] in scenarios))


def _pct(value):
    return None if value is None else f"{100 * value:+.0f}%"


def _paper_column(task: str) -> str:
    """Header of the paper's column beside ``task``: the paper's environment by name where it is another task."""
    env = paper.SEMANTIC_ENV.get(task)
    if env is None or env.lower() == task:
        return f"{task} (paper)"
    return f"{env} (paper), for {task}"


def auroc_table(cells: list[dict], severity: str) -> Table:
    """Table 1 (``"minor"``) or 2 (``"severe"``): mean AUROC over the semantic scenarios per detector and task."""
    tasks = _tasks(_select(cells, severity=severity), SEMANTIC_SCENARIOS)
    detectors = list(dict.fromkeys(c["detector"] for c in cells if not c["detector"].startswith("PEDM-")))
    header = ["AUROC"] + [h for t in tasks for h in (t, _paper_column(t))]
    reward = ["reward"]
    for t in tasks:
        own = _select(cells, t, None, severity, SEMANTIC_SCENARIOS)
        first = own[0]["detector"] if own else None
        reward += [_pct(_mean([c["return_change"] for c in own if c["detector"] == first])),
                   _pct(paper.REWARD_CHANGE[severity].get(paper.SEMANTIC_ENV.get(t)))]
    rows = [reward]
    for d in detectors:
        row = [d]
        for t in tasks:
            row += [_mean([c["auroc"] for c in _select(cells, t, d, severity, SEMANTIC_SCENARIOS)]),
                    paper.paper_auroc(t, d, severity)]
        rows.append(row)
    number = 1 if severity == "minor" else 2
    return Table(f"Table {number} — {severity} disturbances: AUROC (mean over scenarios) and reward change",
                 header, rows)


def sensor_table(cells: list[dict], detector: str = "PEDM") -> Table:
    """Table 3: AUROC and return per sensor scenario on the sensor-suite tasks, the paper's PEDM beside."""
    tasks = _tasks(cells, SENSOR_SCENARIOS)
    header = ["scenario"] + [h for t in tasks for h in (f"{t} AUROC", "(paper)", f"{t} return", "(paper)")]
    rows = []
    for scenario in ("nominal",) + SENSOR_SCENARIOS + ("average",):
        row = [scenario]
        for t in tasks:
            theirs = paper.TABLE3.get(paper.SENSOR_ENV.get(t), {}).get(scenario, (None, None))
            pick = SENSOR_SCENARIOS if scenario == "average" else (scenario,)
            own = _select(cells, t, detector, None, pick)
            auroc = None if scenario == "nominal" else _mean([c["auroc"] for c in own])
            row += [auroc, theirs[0], _mean([c["return"] for c in own]), theirs[1]]
        rows.append(row)
    return Table(f"Table 3 — sensor scenarios: {detector} AUROC and mean episode return", header, rows)


def scoring_table(cells: list[dict]) -> Table:
    """Table 4: severe-average AUROC of PEDM's scoring techniques."""
    tasks = _tasks(_select(cells, severity="severe"), SEMANTIC_SCENARIOS)
    header = ["AUROC"] + [h for t in tasks for h in (t, _paper_column(t))]
    rows = []
    for name, label in SCORING_ROWS:
        row = [label]
        for t in tasks:
            row += [_mean([c["auroc"] for c in _select(cells, t, name, "severe", SEMANTIC_SCENARIOS)]),
                    paper.TABLE4[name].get(paper.SEMANTIC_ENV.get(t))]
        rows.append(row)
    return Table("Table 4 — scoring techniques: AUROC (mean over severe scenarios)", header, rows)


def f1_table(cells: list[dict], detector: str = "PEDM") -> Table:
    """Table 5: severe-average F1 at each threshold rule."""
    tasks = _tasks(_select(cells, severity="severe"), SEMANTIC_SCENARIOS)
    header = ["F1"] + [h for t in tasks for h in (t, _paper_column(t))]
    rows = []
    for rule, label in RULE_ROWS:
        row = [label]
        for t in tasks:
            own = _select(cells, t, detector, "severe", SEMANTIC_SCENARIOS)
            row += [_mean([c["alarms"][rule]["f1"] for c in own]), paper.TABLE5[rule].get(paper.SEMANTIC_ENV.get(t))]
        rows.append(row)
    return Table(f"Table 5 — {detector} F1 per threshold rule (mean over severe scenarios)", header, rows)


def alarm_table(cells: list[dict], rule: str = "max") -> Table:
    """Alarm behaviour at one threshold rule, severe semantic scenarios averaged, per task and detector."""
    header = ["task", "detector", "AUROC", "AP", "FPR95", "F1", "detected", "median delay", "flags after onset",
              "false alarms / ep. before onset", "false alarms / nominal ep.", "nominal ep. with alarm"]
    rows = []
    for t in _tasks(cells, SEMANTIC_SCENARIOS):
        for d in dict.fromkeys(c["detector"] for c in cells if c["task"] == t):
            own = _select(cells, t, d, "severe", SEMANTIC_SCENARIOS)
            nominal = _select(cells, t, d, None, ("nominal",))
            if not own:
                continue
            a = [c["alarms"][rule] for c in own]
            n = nominal[0]["alarms"][rule] if nominal else {}
            rows.append([t, d, _mean([c["auroc"] for c in own]), _mean([c["ap"] for c in own]),
                         _mean([c["fpr95"] for c in own]), _mean([x["f1"] for x in a]),
                         _mean([x["detected_share"] for x in a]), _mean([x["median_delay"] for x in a]),
                         _mean([x["flag_rate_after"] for x in a]), _mean([x["false_alarms_per_episode"] for x in a]),
                         n.get("false_alarms_per_episode"), n.get("false_alarm_episodes")])
    return Table(f"Alarms at the '{rule}' threshold (severe scenarios averaged; delay in steps)", header, rows)


def _alarm_entry(cell: dict | None) -> str:
    if cell is None:
        return "—"
    if "false_alarms" in cell:
        low, high = cell["ci"]
        return f"{cell['false_alarms']}/{cell['episodes']} ({100 * low:.0f}–{100 * high:.0f} %)"
    if cell["detected"] is None:
        return "—"
    delay = "—" if cell["median_delay"] is None else f"{cell['median_delay']:.0f}"
    return f"{100 * cell['detected']:.0f} % · {delay} · {cell['auroc']:.2f}"


def calibrated_alarm_table(cells: list[dict]) -> Table:
    """The calibrated alarms per (task, scenario, severity): detected share · median delay · AUROC, and the
    held-out nominal false alarms (with their 95 % interval) in each task's ``nominal`` row; where the cells hold
    the visibility oracle's rows, a first column with the cell's visibility (median share of post-onset steps the
    fault changes by more than the model's nominal residual spread) and its median scaled effect.

    Example:
        >>> cells = [dict(kind="alarm", task="t", detector="monitor", scenario="force", severity="severe",
        ...               detected=0.95, median_delay=3.0, pre_onset=0.0, auroc=0.99, episodes=20),
        ...          dict(kind="alarm", task="t", detector="monitor", scenario="nominal", severity=None,
        ...               false_alarms=2, episodes=40, ci=[0.006, 0.169])]
        >>> calibrated_alarm_table(cells).rows
        [['t', 'nominal', '—', '2/40 (1–17 %)'], ['t', 'force', 'severe', '95 % · 3 · 0.99']]
        >>> oracle = dict(kind="visibility", task="t", scenario="force", severity="severe", visibility=0.8,
        ...               scaled_effect=2.34)
        >>> calibrated_alarm_table(cells + [oracle]).rows[1]
        ['t', 'force', 'severe', '80 % · 2.3', '95 % · 3 · 0.99']
    """
    alarms = [c for c in cells if c.get("kind") == "alarm" and c.get("magnitude") is None]  # Fig. 4's sweep apart
    oracle = {(c["task"], c["scenario"], c["severity"]): c for c in cells if c.get("kind") == "visibility"}
    found = {c["detector"] for c in alarms}
    detectors = [d for d in ALARMS if d in found] + sorted(found - set(ALARMS))
    order = {name: i for i, name in enumerate(("nominal",) + SEMANTIC_SCENARIOS + SENSOR_SCENARIOS)}
    index = {(c["task"], c["scenario"], c["severity"], c["detector"]): c for c in alarms}
    keys = sorted({k[:3] for k in index}, key=lambda k: (k[0], k[1] != "nominal", k[2] or "", order.get(k[1], 99)))
    rows = [[t, s, v or "—", *([_visibility_entry(oracle.get((t, s, v)), s)] if oracle else []),
             *(_alarm_entry(index.get((t, s, v, d))) for d in detectors)] for t, s, v in keys]
    rate = alarms[0]["false_alarm_rate"] if alarms and "false_alarm_rate" in alarms[0] else None
    budget = "" if rate is None else f" at {100 * rate:g} % per episode"
    header = ["task", "scenario", "severity", *(["visibility · effect"] if oracle else []), *detectors]
    return Table(f"Calibrated alarms{budget}: detected share · median delay (steps) · AUROC; nominal rows: "
                 "held-out episodes with a false alarm", header, rows)


def _visibility_entry(row: dict | None, scenario: str) -> str:
    if scenario == "nominal":
        return ""
    if row is None or row["visibility"] is None:
        return "—"
    effect = f"{row['scaled_effect']:.1f}" if row["scaled_effect"] < 100 else f"{row['scaled_effect']:.0f}"
    return f"{100 * row['visibility']:.0f} % · {effect}"


def disturbance_table(cells: list[dict]) -> Table:
    """Table 7 shape: every (task, scenario, severity, detector) with AUROC / AP / FPR95, the paper's beside."""
    header = ["task", "scenario", "severity", "magnitude", "detector", "AUROC", "AUROC (paper)", "AP", "AP (paper)",
              "FPR95", "FPR95 (paper)", "F1 max", "detected", "median delay", "return", "return change"]
    order = {name: i for i, name in enumerate(SEMANTIC_SCENARIOS + SENSOR_SCENARIOS)}
    detectors = {name: i for i, name in enumerate(dict.fromkeys(c["detector"] for c in cells))}
    perturbed = sorted((c for c in cells if c["scenario"] != "nominal"), key=lambda c: (
        c["task"], c.get("magnitude") is not None, c["severity"], order.get(c["scenario"], 99),
        c.get("magnitude") or 0.0, detectors[c["detector"]]))
    rows = []
    for c in perturbed:
        theirs = (paper.paper_row(c["task"], c["detector"], c["severity"], c["scenario"])
                  if c.get("magnitude") is None else None) or {}
        a = c["alarms"]["max"]
        rows.append([c["task"], c["scenario"], c["severity"], c.get("magnitude"), c["detector"], c["auroc"],
                     theirs.get("auroc"), c["ap"], theirs.get("ap"), c["fpr95"], theirs.get("fpr95"), a["f1"],
                     a["detected_share"], a["median_delay"], c["return"], c["return_change"]])
    return Table("Table 7 shape — per disturbance", header, rows)


def all_tables(cells: list[dict]) -> dict[str, Table]:
    """Every table the run's cells support, by file stem."""
    tables, alarms = {}, [c for c in cells if c.get("kind") in ("alarm", "visibility")]
    cells = [c for c in cells if "kind" not in c]
    for severity, stem in (("minor", "table1_minor"), ("severe", "table2_severe")):
        if _select(cells, severity=severity, scenarios=SEMANTIC_SCENARIOS):
            tables[stem] = auroc_table(cells, severity)
    if _select(cells, scenarios=SENSOR_SCENARIOS):
        tables["table3_sensor"] = sensor_table(cells)
    if _select(cells, detector="PEDM", severity="severe", scenarios=SEMANTIC_SCENARIOS):
        tables["table4_scoring"] = scoring_table(cells)
        tables["table5_f1"] = f1_table(cells)
    tables["alarms"] = alarm_table(cells)
    tables["table7_per_disturbance"] = disturbance_table(cells)
    if any(c["kind"] == "alarm" for c in alarms):
        tables["calibrated_alarms"] = calibrated_alarm_table(alarms)
    return tables
