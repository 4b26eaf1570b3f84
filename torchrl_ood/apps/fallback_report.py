"""The bookkeeping and the page of ``torchrl-ood fallback-eval``: per-episode records -> figures with intervals.

Per (task, row, condition) :func:`summarise` gives the mean return with its 95 % Student-t interval, the share of
episodes with an unsafe event (95 % Wilson interval) and the median steps from the fault onset to it, the share
of episodes the fallback took over, the *false* take-overs (before the onset; every take-over of a nominal
episode), the share of episodes taken over after the onset with the median delay from the onset, and the share of
steps on the fallback. :func:`aims` checks the guarded-with-robust-fallback condition against the aims of issue 30
(and says, from the same data, why a missed one is missed); :func:`render` writes the page block from the result
data, the budget trade-off table included.

Example:
    >>> ep = lambda ret, unsafe, take: {"return": ret, "steps": 100, "onset": 50, "unsafe_at": unsafe,
    ...                                 "takeover_at": take, "takeovers": int(take >= 0), "fallback_steps": 0}
    >>> s = summarise([ep(100.0, -1, 60), ep(80.0, 90, 20)])
    >>> s["return"], s["unsafe_share"], s["takeover_share"], s["false_takeover_share"], s["median_time_to_unsafe"]
    (90.0, 0.5, 1.0, 0.5, 40.0)
    >>> s["detected_share"], s["median_takeover_delay"]
    (0.5, 10.0)
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from statistics import mean, median, stdev

from scipy.stats import binomtest
from scipy.stats import t as student_t

from torchrl_ood.envs.safety import UNSAFE_EVENTS
from torchrl_ood.metrics import wilson

#: how the page names each condition (column headers).
LABELS = {"primary": "primary", "robust": "robust", "guarded:robust": "guarded: robust",
          "guarded:neutral": "guarded: neutral", "guarded:hold": "guarded: hold",
          "guarded:damping": "guarded: damping", "switch:robust": "CPS: robust"}
#: the aims of issue 30 (see :func:`aims`): returns within 2 %, unsafe shares within 5 points.
RETURN_TOLERANCE, UNSAFE_POINTS = 0.02, 0.05
GUARDED, SWITCH = "guarded:robust", "switch:robust"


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


def _median(values: list[float]) -> float:
    return float(median(values)) if values else math.nan


def summarise(records: list[dict]) -> dict:
    """The figures of one condition from its per-episode records (see the module docstring)."""
    n = len(records)
    returns = [r["return"] for r in records]
    unsafe = [r for r in records if r["unsafe_at"] >= 0]
    key = "would_takeover_at" if any("would_takeover_at" in r for r in records) else "takeover_at"
    taken = [r for r in records if r.get(key, -1) >= 0]
    detected = [r for r in taken if r["onset"] is not None and r[key] >= r["onset"]]
    return {
        "episodes": n, "return": mean(returns), "return_ci": t_interval(returns),
        "unsafe_share": len(unsafe) / n, "unsafe_ci": wilson(len(unsafe), n),
        "median_time_to_unsafe": _median([r["unsafe_at"] - (r["onset"] or 0) for r in unsafe]),
        "takeover_share": len(taken) / n, "takeovers": len(taken), "takeover_ci": wilson(len(taken), n),
        "false_takeover_share": sum(_false_takeovers(r, key) > 0 for r in records) / n,
        "false_takeovers_per_episode": mean(_false_takeovers(r, key) for r in records),
        "detected_share": len(detected) / n,
        "median_takeover_delay": _median([r[key] - r["onset"] for r in detected]),
        "fallback_step_share": sum(r["fallback_steps"] for r in records) / max(sum(r["steps"] for r in records), 1),
        "would_takeover": key == "would_takeover_at",
    }


def _return_floor(reference: float) -> float:
    """``reference`` less the return tolerance of its magnitude (negative returns too)."""
    return reference - RETURN_TOLERANCE * abs(reference)


def _check(scenario: str, aim: str, value: float, target: float, at_least: bool, **extra) -> dict:
    margin = value - target if at_least else target - value
    return {"scenario": scenario, "aim": aim, "value": value, "target": target, "margin": margin,
            "met": margin >= -1e-9, **extra}


def aims(task_result: dict) -> list[dict]:
    """The aims of issue 30 for ``guarded:robust``, one check per row and aim (``margin`` < 0: missed by that much):

    - ``return``: nominal, >= the primary's - 2 %; under a fault, >= max(primary's, robust's) - 2 %;
    - ``unsafe`` (faults, tasks with an unsafe event): share <= min(primary's, robust's) + 5 points;
    - ``takeovers`` (nominal): share <= the budget up to sampling, i.e. the share's 95 % Wilson interval reaches
      the budget (``value``: the share, ``low``: the interval's low end, which the margin is measured from);
    - ``cps_return`` / ``cps_unsafe``: equal or better than ``ConditionalPolicySwitch`` with the same monitor and
      fallback, within the same tolerances (return >= CPS's - 2 %, unsafe share <= CPS's + 5 points).

    Example:
        >>> ep = lambda ret, unsafe: {"return": ret, "steps": 100, "onset": 50, "unsafe_at": unsafe,
        ...                           "takeover_at": 60, "takeovers": 1, "fallback_steps": 40}
        >>> row = {"scenario": "force", "conditions": {"primary": [ep(100.0, 70)], "robust": [ep(120.0, -1)],
        ...                                           "guarded:robust": [ep(110.0, -1)]}}
        >>> [(a["aim"], a["met"], round(a["margin"], 2)) for a in aims({"config": {"budget": 0.05}, "rows": [row]})]
        [('return', False, -7.6), ('unsafe', True, 0.05)]
    """
    budget, out = task_result["config"]["budget"], []
    for row in task_result["rows"]:
        c = {name: summarise(recs) for name, recs in row["conditions"].items()}
        if GUARDED not in c:
            continue
        g, p, scenario = c[GUARDED], c["primary"], row["scenario"]
        unsafe = task_result.get("unsafe_event", True) is not None
        if scenario == "nominal":
            out.append(_check(scenario, "return", g["return"], _return_floor(p["return"]), True))
            low = g["takeover_ci"][0]  # up to sampling: the margin is the interval's, not the share's
            out.append({**_check(scenario, "takeovers", low, budget, False), "value": g["takeover_share"], "low": low})
        else:
            best = max(p["return"], c["robust"]["return"])
            out.append(_check(scenario, "return", g["return"], _return_floor(best), True))
            if unsafe:
                safest = min(p["unsafe_share"], c["robust"]["unsafe_share"])
                out.append(_check(scenario, "unsafe", g["unsafe_share"], safest + UNSAFE_POINTS, False))
        if SWITCH in c:
            cps = c[SWITCH]
            out.append(_check(scenario, "cps_return", g["return"], _return_floor(cps["return"]), True))
            if unsafe:
                out.append(_check(scenario, "cps_unsafe", g["unsafe_share"], cps["unsafe_share"] + UNSAFE_POINTS,
                                  False))
    return out


def why_missed(row: dict) -> list[str]:
    """Facts from the row's data that explain a missed aim under a fault: a fault the monitor does not see (taken
    over after the onset in under half the episodes), a take-over later than the primary's failure, a fallback
    that is itself hurt by the fault (unsafe alone at least as often as the primary, or a lower return), or else
    a hand-over that costs (guarded worse than either policy alone), and false take-overs.

    Example:
        >>> ep = lambda ret, unsafe, take: {"return": ret, "steps": 100, "onset": 50, "unsafe_at": unsafe,
        ...                                 "takeover_at": take, "takeovers": int(take >= 0), "fallback_steps": 0}
        >>> why_missed({"scenario": "force", "conditions": {"primary": [ep(90.0, 60, -1)],
        ...             "robust": [ep(90.0, 62, -1)], "guarded:robust": [ep(90.0, 60, -1)]}})
        ['the monitor took over after the onset in 0 % of episodes', 'the robust fallback is itself hurt by the fault (alone: robust 90.0, 100 % unsafe; primary 90.0, 100 % unsafe)']
    """
    c = {name: summarise(recs) for name, recs in row["conditions"].items()}
    g, p, r = c[GUARDED], c["primary"], c["robust"]
    facts = []
    if g["detected_share"] < 0.5:
        facts.append(f"the monitor took over after the onset in {_pct(g['detected_share'])} of episodes")
    elif p["unsafe_share"] > 0 and g["median_takeover_delay"] >= p["median_time_to_unsafe"]:
        facts.append(f"the take-over comes a median {_num(g['median_takeover_delay'])} steps after the onset, the "
                     f"primary alone fails after {_num(p['median_time_to_unsafe'])}")
    alone = (f"alone: robust {r['return']:.1f}, {_pct(r['unsafe_share'])} unsafe; primary {p['return']:.1f}, "
             f"{_pct(p['unsafe_share'])} unsafe")
    if (r["unsafe_share"] > 0 and r["unsafe_share"] >= p["unsafe_share"] - UNSAFE_POINTS) \
            or r["return"] < _return_floor(p["return"]):
        facts.append(f"the robust fallback is itself hurt by the fault ({alone})")
    elif g["unsafe_share"] > max(p["unsafe_share"], r["unsafe_share"]) \
            or g["return"] < _return_floor(min(p["return"], r["return"])):
        facts.append(f"guarded is worse than either policy alone, so the hand-over itself costs ({alone})")
    if g["false_takeover_share"] > 0:
        facts.append(f"false take-overs before the onset in {_pct(g['false_takeover_share'])} of episodes")
    paired = paired_difference(row)
    return facts + ([paired] if paired else [])


def paired(a: list[dict], b: list[dict]) -> dict:
    """Two conditions' episodes of one row, paired seed by seed (they must have run the same seeds): the mean
    return difference ``b - a`` with its 95 % Student-t half-width, the episodes unsafe only under ``a`` / only under
    ``b``, and the exact McNemar p-value (a two-sided binomial test on those discordant episodes).

    Example:
        >>> ep = lambda seed, ret, unsafe: {"seed": seed, "return": ret, "unsafe_at": unsafe}
        >>> c = paired([ep(0, 90.0, 50), ep(1, 100.0, -1)], [ep(0, 100.0, -1), ep(1, 100.0, -1)])
        >>> c["return_diff"], c["only_a"], c["only_b"], c["p"]
        (5.0, 1, 0, 1.0)
    """
    if [r.get("seed") for r in a] != [r.get("seed") for r in b]:
        raise ValueError("the two conditions did not run the same seeds")
    diff = [y["return"] - x["return"] for x, y in zip(a, b)]
    only_a = sum(x["unsafe_at"] >= 0 > y["unsafe_at"] for x, y in zip(a, b))
    only_b = sum(y["unsafe_at"] >= 0 > x["unsafe_at"] for x, y in zip(a, b))
    discordant = only_a + only_b
    return {"episodes": len(diff), "return_diff": mean(diff), "return_ci": t_interval(diff), "only_a": only_a,
            "only_b": only_b, "p": binomtest(only_b, discordant).pvalue if discordant else 1.0}


def paired_difference(row: dict) -> str | None:
    """Guarded against the better policy alone, :func:`paired` on the row's seeds: the return difference to the one
    with the higher mean return, the episodes unsafe only guarded / only for the safer one alone: whether a missed
    aim is a difference the row's episodes can tell from sampling. ``None`` when the conditions did not record or
    share their seeds.

    Example:
        >>> ep = lambda seed, ret, unsafe: {"seed": seed, "return": ret, "steps": 100, "onset": 50,
        ...                                 "unsafe_at": unsafe, "takeover_at": 60, "takeovers": 1, "fallback_steps": 0}
        >>> row = {"conditions": {"primary": [ep(s, 90.0, 70) for s in range(4)],
        ...                       "robust": [ep(s, 100.0, -1) for s in range(4)],
        ...                       "guarded:robust": [ep(0, 80.0, 60), ep(1, 96.0, -1), ep(2, 98.0, -1), ep(3, 98.0, -1)]}}
        >>> paired_difference(row)
        'paired on the same 4 seeds: guarded − robust return -7.0 [-20.9, +6.9]; unsafe only guarded in 1 episode(s), only robust in 0 (exact McNemar p = 1.00)'
    """
    guarded, alone = row["conditions"][GUARDED], {n: row["conditions"][n] for n in ("primary", "robust")}
    seeds = [[r.get("seed") for r in recs] for recs in (guarded, *alone.values())]
    if None in seeds[0] or any(s != seeds[0] for s in seeds):
        return None
    better = max(alone, key=lambda name: mean(r["return"] for r in alone[name]))
    safer = min(alone, key=lambda name: sum(r["unsafe_at"] >= 0 for r in alone[name]))
    ret, unsafe = paired(alone[better], guarded), paired(alone[safer], guarded)
    d, half = ret["return_diff"], ret["return_ci"]
    return (f"paired on the same {ret['episodes']} seeds: guarded − {better} return {d:+.1f} "
            f"[{d - half:+.1f}, {d + half:+.1f}]; unsafe only guarded in {unsafe['only_b']} "
            f"episode(s), only {safer} in {unsafe['only_a']} (exact McNemar p = {unsafe['p']:.2f})")


def switching_text(cfg: dict) -> str:
    """The switching rule of a run's config in words (``mode``; ``hand_back`` for hysteresis).

    Example:
        >>> switching_text({"mode": "hysteresis", "hand_back": 3})
        '`hysteresis` (back to the primary after 3 consecutive clear steps)'
    """
    return f"`{cfg['mode']}`" + {
        "latch": " (the fallback acts from the step after the first alarm to the end of the episode)",
        "hysteresis": f" (back to the primary after {cfg.get('hand_back', 1)} consecutive clear steps)",
    }.get(cfg["mode"], "")


def _num(x: float, digits: int = 0) -> str:
    return "–" if x is None or x != x else f"{x:.{digits}f}"


def _pct(x: float) -> str:
    return "–" if x is None or x != x else f"{100 * x:.0f} %"


def _points(x: float) -> str:
    return f"{100 * x:.0f} points"


def _steps(x: float) -> str:
    return f"{_num(x)} step{'' if x == 1 else 's'}"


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
    when = "" if s["unsafe_share"] == 0 else f", {_steps(s['median_time_to_unsafe'])}"
    return f"{_pct(s['unsafe_share'])} [{_pct(lo)}, {_pct(hi)}]{when}"


def _takeover_cell(s, name, row):
    if name == "robust":
        return "–"
    delay = "" if s["detected_share"] == 0 else f", {_steps(s['median_takeover_delay'])}"
    if name.startswith("switch:"):
        return f"{_pct(s['takeover_share'])} ({_pct(s['fallback_step_share'])} of steps){delay}"
    return f"{_pct(s['takeover_share'])}, false {_pct(s['false_takeover_share'])}{delay}"


def _verdict(a: dict) -> str:
    if a["aim"] == "takeovers":
        text = f"{_pct(a['value'])}, interval from {_pct(a['low'])}, ≤ {_pct(a['target'])}"
        return text + (": met" if a["met"] else f": **not met** (the interval starts {_points(-a['margin'])} above)")
    share = a["aim"] in ("unsafe", "cps_unsafe")
    fmt = _pct if share else (lambda x: f"{x:.1f}")
    by = _points(-a["margin"]) if share else f"{-a['margin']:.1f}"
    return f"{fmt(a['value'])} {'≤' if share else '≥'} {fmt(a['target'])}" + (
        ": met" if a["met"] else f": **not met** (by {by})")


def _aims_table(res: dict) -> list[str]:
    checks = aims(res)
    if not checks:
        return []
    by_row: dict[str, dict] = {}
    for a in checks:
        by_row.setdefault(a["scenario"], {})[a["aim"]] = a
    lines = ["Aims of issue 30 for `guarded: robust` (the figures above; *why* gives the row's own data where an aim "
             "is missed under a fault):", "",
             "| scenario | return ≥ primary − 2 % (nominal), ≥ max(primary, robust) − 2 % (faults) | unsafe share ≤ "
             "min(primary, robust) + 5 points | take-overs ≤ budget + sampling (95 % interval) | ≥ CPS (return − 2 %; "
             "unsafe + 5 points) | why |", "|---|---|---|---|---|---|"]
    rows = {row["scenario"]: row for row in res["rows"]}
    for scenario, a in by_row.items():
        cell = lambda name: _verdict(a[name]) if name in a else "–"
        cps = "; ".join(_verdict(a[k]) for k in ("cps_return", "cps_unsafe") if k in a) or "–"
        missed = scenario != "nominal" and not all(x["met"] for x in a.values())
        why = "; ".join(why_missed(rows[scenario])) if missed else ""
        lines.append(f"| {scenario} | {cell('return')} | {cell('unsafe')} | {cell('takeovers')} | {cps} | "
                     f"{why or '–'} |")
    return lines + [""]


def tradeoff(res: dict) -> dict[float, dict[str, dict]]:
    """Per budget (sorted), per row: the figures of the primary guarded by the robust fallback with the monitor
    recalibrated to that budget (the evaluation budget's are ``guarded:robust``)."""
    budget, out = res["config"]["budget"], {}
    for row in res["rows"]:
        runs = {float(b): recs for b, recs in row.get("tradeoff", {}).items()}
        if GUARDED in row["conditions"]:
            runs[budget] = row["conditions"][GUARDED]
        for b, recs in runs.items():
            out.setdefault(b, {})[row["scenario"]] = summarise(recs)
    return dict(sorted(out.items()))


def _tradeoff_table(res: dict) -> list[str]:
    table = tradeoff(res)
    if len(table) < 2:
        return []
    budgets, scenarios = list(table), [row["scenario"] for row in res["rows"]]
    thresholds = res["monitor"]["thresholds"]
    lines = ["The budget trade-off: the primary guarded by the robust fallback, the same PEDM recalibrated to each "
             "per-episode false-alarm budget (the column), on the same episodes as above. Cells: mean return; "
             "unsafe share (nominal: take-over share, every one false):", "",
             "| scenario | " + " | ".join(f"budget {_pct(b)}" for b in budgets) + " |",
             "|---" * (len(budgets) + 1) + "|",
             "| threshold | " + " | ".join(f"{thresholds[f'{b:g}']:.4g}" for b in budgets) + " |"]
    for scenario in scenarios:
        cells = [f"{s['return']:.1f}; " + (f"take-overs {_pct(s['takeover_share'])}" if scenario == "nominal"
                                            else f"{_pct(s['unsafe_share'])} unsafe")
                 for s in (table[b][scenario] for b in budgets)]
        lines.append(f"| {scenario} | " + " | ".join(cells) + " |")
    faults = [s for s in scenarios if s != "nominal"]
    if faults:
        cells = [f"{mean(table[b][f]['return'] for f in faults):.1f}; "
                 f"{_pct(mean(table[b][f]['unsafe_share'] for f in faults))} unsafe" for b in budgets]
        lines.append("| mean over the faults | " + " | ".join(cells) + " |")
        lines += ["", f'<div class="tradeoff-plot">{tradeoff_plot(res)}</div>']
    return lines + [""]


#: the trade-off plot's series: (label, colour, share drawn from the nominal row's and the faults' figures).
_SERIES = (("take-overs of nominal episodes", "#d62728", lambda nominal, faults, ref: nominal["takeover_share"]),
           ("unsafe episodes (mean over the faults)", "#1f77b4",
            lambda nominal, faults, ref: mean(f["unsafe_share"] for f in faults)),
           ("return (mean over the faults, share of the primary's nominal)", "#2ca02c",
            lambda nominal, faults, ref: mean(f["return"] for f in faults) / ref))


def tradeoff_plot(res: dict, width: int = 560, height: int = 260) -> str:
    """The trade-off table's budget columns as an inline SVG (0-100 % against the budget), drawn from the data.

    Example:
        >>> rec = lambda ret, take: {"return": ret, "steps": 200, "onset": None, "unsafe_at": -1,
        ...                          "takeover_at": take, "takeovers": int(take >= 0), "fallback_steps": 0}
        >>> row = lambda name, runs: {"scenario": name, "conditions": {"primary": runs[0], "guarded:robust": runs[0]},
        ...                           "tradeoff": {"0.2": runs[1]}}
        >>> res = {"config": {"budget": 0.05}, "rows": [row("nominal", ([rec(200.0, -1)], [rec(200.0, 3)])),
        ...                                           row("force", ([rec(100.0, 9)], [rec(150.0, 9)]))]}
        >>> svg = tradeoff_plot(res)
        >>> svg.startswith("<svg") and svg.count("<polyline") == 3 and "budget 20 %" in svg
        True
    """
    table = tradeoff(res)
    budgets = list(table)
    ref = summarise(res["rows"][0]["conditions"]["primary"])["return"]
    left, right, top, bottom = 50, 20, 20, 100
    x = {b: left + (width - left - right) * (i + 0.5) / len(budgets) for i, b in enumerate(budgets)}
    y = lambda share: top + (height - top - bottom) * (1 - share)
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" font-size="12" '
             'font-family="sans-serif" role="img" aria-label="budget trade-off">']
    for share in (0, 0.25, 0.5, 0.75, 1):
        parts.append(f'<line x1="{left}" x2="{width - right}" y1="{y(share):.1f}" y2="{y(share):.1f}" '
                     f'stroke="#ddd"/><text x="{left - 6}" y="{y(share) + 4:.1f}" text-anchor="end">'
                     f'{_pct(share)}</text>')
    parts += [f'<text x="{x[b]:.1f}" y="{height - bottom + 18}" text-anchor="middle">budget {_pct(b)}</text>'
              for b in budgets]
    series = _SERIES if ref > 0 else _SERIES[:2]  # a return share needs a positive nominal return
    for i, (label, colour, value) in enumerate(series):
        points = [(x[b], y(value(table[b]["nominal"], [f for n, f in table[b].items() if n != "nominal"], ref)))
                  for b in budgets]
        parts.append(f'<polyline fill="none" stroke="{colour}" stroke-width="2" points="'
                     + " ".join(f"{px:.1f},{py:.1f}" for px, py in points) + '"/>')
        parts += [f'<circle cx="{px:.1f}" cy="{py:.1f}" r="3" fill="{colour}"/>' for px, py in points]
        ly = height - bottom + 40 + 18 * i
        parts.append(f'<line x1="{left}" x2="{left + 24}" y1="{ly - 4}" y2="{ly - 4}" stroke="{colour}" '
                     f'stroke-width="2"/><text x="{left + 30}" y="{ly}">{label}</text>')
    return "".join(parts) + "</svg>"


def render_task(res: dict) -> list[str]:
    m, cfg = res["monitor"], res["config"]
    nominal = summarise(res["rows"][0]["conditions"]["primary"])
    lo, hi = nominal["takeover_ci"]
    threshold = m["thresholds"][f"{cfg['budget']:g}"]
    lines = [f"### {res['task']} ({res['env_id']}, horizon {res['horizon']})", "", _provenance(res), "",
             f"Monitor: `fit_monitor` at a {_pct(cfg['budget'])} per-episode false-alarm budget (threshold "
             f"{threshold:.4g}); its PEDM trained on {m['train_episodes']} nominal "
             f"episodes of the primary (env seeds {m['seeds']['train'][0]}–{m['seeds']['train'][1]}), standardised "
             f"on {m['standardisation_episodes']} and thresholded on {m['threshold_episodes']} other nominal "
             f"episodes (seeds {m['seeds']['calibration'][0]}–{m['seeds']['calibration'][1]}), none of them an "
             f"evaluation episode. On the {nominal['episodes']} held-out nominal episodes of the first row it "
             f"alarmed in {nominal['takeovers']} ({_pct(nominal['takeover_share'])} [{_pct(lo)}, {_pct(hi)}]). "
             f"Switching: {switching_text(cfg)}. Unsafe event: {res['unsafe_event'] or 'none defined (no failure state)'}.", "",
             "Return (mean ± 95 % t-interval half-width):", ""]
    lines += _table(res, _return_cell, "scenario") + [""]
    if res["unsafe_event"]:
        lines += ["Episodes with an unsafe event (share [95 % Wilson interval], median steps from the fault onset "
                  "to it):", ""]
        lines += _table(res, _unsafe_cell, "scenario") + [""]
    lines += ["Take-overs: share of episodes where the fallback took control, *false* ones (before the onset; "
              "on nominal episodes every take-over is false), and the median steps from the onset to the take-over "
              "(episodes taken over after the onset). For `primary` the take-overs the monitor would have "
              "caused (shadow mode); for `CPS` the share of episodes and of env steps the switch stepped the "
              "fallback:", ""]
    lines += _table(res, _takeover_cell, "scenario") + [""]
    det = ["| scenario | AUROC | flags after onset | false alarms (pre-onset steps) |", "|---|---|---|---|"]
    det += [f"| {r['scenario']} | {_num(r['detection']['auroc'], 2)} | {_pct(r['detection']['flag_rate'])} | "
            f"{_pct(r['detection']['false_alarm_rate'])} |" for r in res["rows"]]
    lines += ["Monitor (shadow mode, the primary in control; per step):", ""] + det + [""]
    return lines + _aims_table(res) + _tradeoff_table(res)


def _provenance(res: dict) -> str:
    cfg, prov = res["config"], res["provenance"]
    versions = ", ".join(f"{k} {prov['versions'][k]}" for k in ("torch", "torchrl", "gymnasium", "mujoco"))
    load = " → ".join(f"{x:.1f}" for x in res["load_average"])
    return (f"Produced by `{res['command']}` on {res['date']} ({res['machine']}; {prov['machine']['cpu']}; "
            f"{versions}) in {res['wall_s'] / 60:.1f} min, 1-minute load average {load} (start → end); "
            "policies (SHA-256): " + ", ".join(f"`{k}` {v[:12]}" for k, v in res["policies"].items()) + ". "
            f"{cfg['episodes']} episodes per row and condition, the same env seeds (so the same fault onsets) in "
            f"every column (seeds: config seed {cfg['seed']} + 1000 × (row + 1) + episode); damping gain "
            f"{cfg['damping_gain']}; PEDM max {cfg['max_epochs']} epochs.")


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
