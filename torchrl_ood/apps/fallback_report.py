"""The bookkeeping and the page of ``torchrl-ood fallback-eval``: per-episode records -> figures with intervals.

Per (task, row, condition) :func:`summarise` gives the mean return with its 95 % Student-t interval, the share of
episodes with an unsafe event (95 % Wilson interval) and the median steps from the fault onset to it, the share
of episodes the fallback took over, the *false* take-overs (before the onset; every take-over of a nominal
episode) and the share of steps on the fallback. :func:`aims` checks the guarded-with-robust-fallback condition
against the fallback's aims; :func:`render` writes the page block from the result data.

Example:
    >>> ep = lambda ret, unsafe, take: {"return": ret, "steps": 100, "onset": 50, "unsafe_at": unsafe,
    ...                                 "takeover_at": take, "takeovers": int(take >= 0), "fallback_steps": 0}
    >>> s = summarise([ep(100.0, -1, 60), ep(80.0, 90, 20)])
    >>> s["return"], s["unsafe_share"], s["takeover_share"], s["false_takeover_share"], s["median_time_to_unsafe"]
    (90.0, 0.5, 1.0, 0.5, 40.0)
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from statistics import mean, median, stdev

from scipy.stats import t as student_t

from torchrl_ood.envs.safety import UNSAFE_EVENTS
from torchrl_ood.metrics import wilson

#: how the page names each condition (column headers).
LABELS = {"primary": "primary", "robust": "robust", "guarded:robust": "guarded: robust",
          "guarded:neutral": "guarded: neutral", "guarded:hold": "guarded: hold",
          "guarded:damping": "guarded: damping", "switch:robust": "CPS: robust"}
#: the fallback's aims: nominal return within 2 % and take-overs on <= 5 % of episodes; under a fault the
#: return >= max(primary, robust) - 2 % and the unsafe share <= half of the primary's.
RETURN_TOLERANCE, TAKEOVER_LIMIT, UNSAFE_RATIO = 0.02, 0.05, 0.5


def unsafe_event(task: str) -> str | None:
    """The task's unsafe event in words (None where it has none)."""
    return UNSAFE_EVENTS.get(task)


def t_interval(values: list[float]) -> float:
    """Half-width of the 95 % Student-t interval of the mean of ``values`` (0 for one value).

    Example:
        >>> round(t_interval([1.0, 2.0, 3.0]), 3)
        2.484
    """
    if len(values) < 2:
        return 0.0
    return float(student_t.ppf(0.975, len(values) - 1) * stdev(values) / math.sqrt(len(values)))


def _false_takeovers(rec: dict, key: str) -> int:
    """Take-overs of an episode before its fault onset (all of them on a nominal episode)."""
    at = rec.get(key, -1)
    if at < 0:
        return 0
    if rec["onset"] is None:
        return rec["takeovers"] if key == "takeover_at" else 1
    return int(at < rec["onset"])


def summarise(records: list[dict]) -> dict:
    """The figures of one condition from its per-episode records (see the module docstring)."""
    n = len(records)
    returns = [r["return"] for r in records]
    unsafe = [r for r in records if r["unsafe_at"] >= 0]
    key = "would_takeover_at" if any("would_takeover_at" in r for r in records) else "takeover_at"
    taken = [r for r in records if r.get(key, -1) >= 0]
    return {
        "episodes": n, "return": mean(returns), "return_ci": t_interval(returns),
        "unsafe_share": len(unsafe) / n, "unsafe_ci": wilson(len(unsafe), n),
        "median_time_to_unsafe": float(median(r["unsafe_at"] - (r["onset"] or 0) for r in unsafe)) if unsafe
        else math.nan,
        "takeover_share": len(taken) / n, "takeover_ci": wilson(len(taken), n),
        "false_takeover_share": sum(_false_takeovers(r, key) > 0 for r in records) / n,
        "false_takeovers_per_episode": mean(_false_takeovers(r, key) for r in records),
        "fallback_step_share": sum(r["fallback_steps"] for r in records) / max(sum(r["steps"] for r in records), 1),
        "would_takeover": key == "would_takeover_at",
    }


def aims(task_result: dict, guarded: str = "guarded:robust") -> list[dict]:
    """Per row: the aim, the figure and whether it is met (``margin``: by how much it is missed, < 0 = missed)."""
    out = []
    for row in task_result["rows"]:
        c = {name: summarise(recs) for name, recs in row["conditions"].items()}
        if guarded not in c:
            continue
        g, p = c[guarded], c["primary"]
        if row["scenario"] == "nominal":
            ref = p["return"] - RETURN_TOLERANCE * abs(p["return"])
            out.append({"scenario": "nominal", "aim": "return >= primary - 2 %", "value": g["return"],
                        "target": ref, "margin": g["return"] - ref})
            out.append({"scenario": "nominal", "aim": "take-overs <= 5 % of episodes", "value": g["takeover_share"],
                        "target": TAKEOVER_LIMIT, "margin": TAKEOVER_LIMIT - g["takeover_share"]})
            continue
        best = max(p["return"], c["robust"]["return"])
        ref = best - RETURN_TOLERANCE * abs(best)
        out.append({"scenario": row["scenario"], "aim": "return >= max(primary, robust) - 2 %",
                    "value": g["return"], "target": ref, "margin": g["return"] - ref})
        if p["unsafe_share"] > 0:
            ref = UNSAFE_RATIO * p["unsafe_share"]
            out.append({"scenario": row["scenario"], "aim": "unsafe share <= half the primary's",
                        "value": g["unsafe_share"], "target": ref, "margin": ref - g["unsafe_share"]})
    for a in out:
        a["met"] = a["margin"] >= 0
    return out


def _num(x: float, digits: int = 0) -> str:
    return "–" if x is None or x != x else f"{x:.{digits}f}"


def _pct(x: float) -> str:
    return "–" if x is None or x != x else f"{100 * x:.0f} %"


def row_line(row: dict) -> str:
    """One console line: every condition's mean return and unsafe share."""
    return "; ".join(f"{name} {s['return']:.1f} ({_pct(s['unsafe_share'])} unsafe)"
                     for name, s in ((n, summarise(r)) for n, r in row["conditions"].items()))


def _table(task_result: dict, cell, header: str) -> list[str]:
    names = list(task_result["rows"][0]["conditions"])
    lines = [f"| {header} | " + " | ".join(LABELS.get(n, n) for n in names) + " |", "|---" * (len(names) + 1) + "|"]
    for row in task_result["rows"]:
        cells = [cell(summarise(row["conditions"][n]), n, row) for n in names]
        lines.append(f"| {row['scenario']} | " + " | ".join(cells) + " |")
    return lines


def _return_cell(s, name, row):
    return f"{s['return']:.1f} ± {s['return_ci']:.1f}"


def _unsafe_cell(s, name, row):
    lo, hi = s["unsafe_ci"]
    when = "" if s["unsafe_share"] == 0 else f", {_num(s['median_time_to_unsafe'])} steps"
    return f"{_pct(s['unsafe_share'])} [{_pct(lo)}, {_pct(hi)}]{when}"


def _takeover_cell(s, name, row):
    if name == "robust":
        return "–"
    if name.startswith("switch:"):
        return f"{_pct(s['takeover_share'])} ({_pct(s['fallback_step_share'])} of steps)"
    return f"{_pct(s['takeover_share'])}, false {_pct(s['false_takeover_share'])}"


def render_task(res: dict) -> list[str]:
    lines = [f"### {res['task']} ({res['env_id']}, horizon {res['horizon']})", "", _provenance(res), "",
             f"Monitor: PEDM threshold {res['threshold']:.4g}, fitted and calibrated on {res['fit_transitions']} "
             f"nominal transitions; unsafe event: {res['unsafe_event'] or 'none defined (no failure state)'}.", "",
             "Return (mean ± 95 % t-interval half-width):", ""]
    lines += _table(res, _return_cell, "scenario") + [""]
    if res["unsafe_event"]:
        lines += ["Episodes with an unsafe event (share [95 % Wilson interval], median steps from the fault onset "
                  "to it):", ""]
        lines += _table(res, _unsafe_cell, "scenario") + [""]
    lines += ["Take-overs: share of episodes where the fallback took control, and *false* ones (before the onset; "
              "on nominal episodes every take-over is false). For `primary` the take-overs the monitor would have "
              "caused (shadow mode); for `CPS` the share of episodes and of env steps the switch stepped the "
              "fallback:", ""]
    lines += _table(res, _takeover_cell, "scenario") + [""]
    det = ["| scenario | AUROC | flags after onset | false alarms (pre-onset steps) |", "|---|---|---|---|"]
    det += [f"| {r['scenario']} | {_num(r['detection']['auroc'], 2)} | {_pct(r['detection']['flag_rate'])} | "
            f"{_pct(r['detection']['false_alarm_rate'])} |" for r in res["rows"]]
    lines += ["Monitor (shadow mode, the primary in control):", ""] + det + [""]
    checks = aims(res)
    if checks:
        lines += ["Aims for `guarded: robust`:", "", "| scenario | aim | value | target | met |", "|---|---|---|---|---|"]
        for a in checks:
            fmt = _pct if "share" in a["aim"] or "take-overs" in a["aim"] else (lambda x: f"{x:.1f}")
            verdict = "met" if a["met"] else f"not met (by {fmt(abs(a['margin']))})"
            lines.append(f"| {a['scenario']} | {a['aim']} | {fmt(a['value'])} | {fmt(a['target'])} | {verdict} |")
        lines.append("")
    return lines


def _provenance(res: dict) -> str:
    cfg = res["config"]
    return (f"Produced by `{res['command']}` on {res['date']} ({res['machine']}) in {res['wall_s'] / 60:.1f} min; "
            "policies (SHA-256): " + ", ".join(f"`{k}` {v[:12]}" for k, v in res["policies"].items()) + ". "
            f"{cfg['episodes']} episodes per row and condition, the same env seeds (so the same fault onsets) in "
            f"every column; fallback mode `{cfg['mode']}`, damping gain {cfg['damping_gain']}; monitor fitted on "
            f"{cfg['fit_episodes'] - cfg['validation']} nominal episodes, threshold `{cfg['rule']}` over "
            f"{cfg['validation']} held-out ones (max {cfg['max_epochs']} epochs).")


def render(data: dict) -> str:
    """The generated block of ``docs/fallback-results.md`` from ``docs/data/fallback-results.json``."""
    return "\n".join(line for res in data["tasks"] for line in render_task(res)).rstrip() + "\n"


def _jsonable(x):
    if isinstance(x, float) and x != x:
        return None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def write(data: dict, path: Path) -> None:
    """Write the result data as strict JSON (NaN as null)."""
    Path(path).write_text(json.dumps(_jsonable(data), indent=1, allow_nan=False) + "\n")
