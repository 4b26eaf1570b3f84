"""Markdown of the generalisation panel (``docs/data/panel.json``, written by ``torchrl-ood panel --export``).

Rows are per (env, policy, detector, cell): ``cell="nominal"`` rows hold the held-out false alarms
(``false_alarms`` of ``episodes``, Clopper-Pearson ``ci``); fault rows hold ``half`` (design / report),
``episodes``, ``detected``, ``median_delay``, ``pre_onset`` and ``auroc``. The page shows the report half as one
table (a cell: detected share · median delay · AUROC per detector) with a per-env summary (mean detected share
over the env's report cells, held-out false alarms pooled over its policies with their interval), then the design
half, labelled. Where the data holds ``visibility`` rows (per env, policy and fault: the oracle's ``visibility``
share and median ``scaled_effect``), the tables get a visibility column and the summary the mean detected share
over the visible cells (visibility ≥ the data's ``visibility_threshold``) per detector.

Example:
    >>> key = dict(env="e", policy="random-0", detector="d")
    >>> rows = [dict(key, cell="nominal", false_alarms=1, episodes=20, ci=[0.0013, 0.2487]),
    ...         dict(key, cell="push", half="report", episodes=10, detected=0.8, median_delay=3.0, auroc=0.91)]
    >>> data = {"rows": rows, "detectors": ["d"], "split": {"seed": 26, "rule": "r"}, "config": {}}
    >>> [line for line in render(data).splitlines() if line.startswith("| e |")]
    ['| e | random-0 | push | 80 % · 3 · 0.91 |', '| e | 80 % | 1/20 (0–25 %) |']
    >>> data["visibility"] = [dict(env="e", policy="random-0", cell="push", visibility=0.9, scaled_effect=4.2)]
    >>> data.update(visibility_threshold=0.5, visibility_rule="visible at 0.5 or more")
    >>> [line for line in render(data).splitlines() if line.startswith("| e |")]
    ['| e | random-0 | push | 90 % (4.2) | 80 % · 3 · 0.91 |', '| e | 1/1 | 80 % | 80 % | 1/20 (0–25 %) |']
"""
from __future__ import annotations

import json
from pathlib import Path

from torchrl_ood.metrics import clopper_pearson


def _cell(row: dict | None) -> str:
    if row is None:
        return "–"
    if not row.get("episodes"):
        return "no episode reached the onset"
    delay = "–" if row.get("median_delay") is None else f"{row['median_delay']:.0f}"
    auroc = "–" if row.get("auroc") is None else f"{row['auroc']:.2f}"
    return f"{100 * row['detected']:.0f} % · {delay} · {auroc}"


def _visibility(row: dict | None) -> str:
    if row is None:
        return "–"
    if row.get("visibility") is None:
        return "no episode reached the onset"
    return f"{100 * row['visibility']:.0f} % ({row['scaled_effect']:.1f})"


def _fault_table(rows: list[dict], detectors: list[str], half: str, visibility: dict | None) -> list[str]:
    index = {(r["env"], r["policy"], r["cell"], r["detector"]): r for r in rows if r.get("half") == half}
    cells = sorted({k[:3] for k in index})
    vis_head, vis_rule = ("visibility | ", "---|") if visibility is not None else ("", "")
    out = [f"| env | policy | fault | {vis_head}" + " | ".join(detectors) + " |",
           f"|---|---|---|{vis_rule}" + "---|" * len(detectors)]
    for e, p, f in cells:
        vis = f"{_visibility(visibility.get((e, p, f)))} | " if visibility is not None else ""
        out.append(f"| {e} | {p} | {f} | {vis}" + " | ".join(_cell(index.get((e, p, f, d))) for d in detectors)
                   + " |")
    return out


def _is_visible(visibility: dict, row: dict) -> bool:
    vis = visibility.get((row["env"], row["policy"], row["cell"]))
    return vis is not None and vis.get("visibility") is not None and vis["visibility"] >= vis["threshold"]


def _mean(values: list[float]) -> str:
    return f"{100 * sum(values) / len(values):.0f} %" if values else "–"


def _visibility_index(panel: dict) -> dict | None:
    """The panel file's oracle rows by (env, policy, cell), each with the file's visibility threshold."""
    if not panel.get("visibility"):
        return None
    threshold = panel["visibility_threshold"]
    return {(v["env"], v["policy"], v["cell"]): {**v, "threshold": threshold} for v in panel["visibility"]}


def _pooled_false_alarms(nominal: list[dict]) -> str:
    """Held-out nominal false alarms pooled over ``nominal`` rows, with the Clopper-Pearson 95 % interval."""
    k, n = sum(r["false_alarms"] for r in nominal), sum(r["episodes"] for r in nominal)
    if not n:
        return "–"
    low, high = clopper_pearson(k, n)
    return f"{k}/{n} ({100 * low:.0f}–{100 * high:.0f} %)"


def _summary(rows: list[dict], detectors: list[str], half: str, visibility: dict | None) -> list[str]:
    envs = sorted({r["env"] for r in rows if r.get("half") == half})
    visible_head = "visible cells | " if visibility is not None else ""
    head = [f"{d}: mean detected | " + (f"{d}: mean detected, visible | " if visibility is not None else "")
            + f"{d}: held-out false alarms" for d in detectors]
    out = [f"| env | {visible_head}" + " | ".join(head) + " |",
           "|---|" + ("---|" if visibility is not None else "") + ("---|" * (3 if visibility else 2)) * len(detectors)]
    for env in envs:
        parts = []
        for d in detectors:
            cells = [r for r in rows if r["env"] == env and r["detector"] == d and r.get("half") == half
                     and r.get("episodes")]
            nominal = [r for r in rows if r["env"] == env and r["detector"] == d and r["cell"] == "nominal"]
            parts.append(_mean([r["detected"] for r in cells]))
            if visibility is not None:
                parts.append(_mean([r["detected"] for r in cells if _is_visible(visibility, r)]))
            parts.append(_pooled_false_alarms(nominal))
        if visibility is not None:
            measured = [r for r in rows if r["env"] == env and r["detector"] == detectors[0]
                        and r.get("half") == half and r.get("episodes")]
            parts.insert(0, f"{sum(_is_visible(visibility, r) for r in measured)}/{len(measured)}")
        out.append(f"| {env} | " + " | ".join(parts) + " |")
    return out


def render(data: dict) -> str:
    """The panel's generated block: report half (table + per-env summary), then the design half, labelled."""
    rows, detectors = data["rows"], list(data["detectors"])
    c, s = data["config"], data["split"]
    visible, visibility = data.get("visibility_threshold"), _visibility_index(data)
    head = [f"Per-episode false-alarm budget {100 * c.get('rate', 0.05):g} % for every detector; a cell reads "
            "detected share (first alarm at or after the onset) · median delay (steps, over detected episodes) · "
            "pooled AUROC. Split seed {seed}: {rule}.".format(**s), ""]
    if visibility is not None:
        head += ["A visibility cell reads the share of post-onset steps at which the fault changes the next state by "
                 "more than the nominal PEDM residual spread (the visibility oracle; median over episodes), with the "
                 f"median scaled effect in brackets; {data['visibility_rule']}. A cell below {100 * visible:.0f} % "
                 "is mostly invisible from single transitions.", ""]
    tables = {half: (_fault_table(rows, detectors, half, visibility), _summary(rows, detectors, half, visibility))
              for half in ("report", "design")}
    visible_note = (f" and over its visible cells (visibility ≥ {100 * visible:.0f} %; 'visible cells' counts "
                    "them)" if visibility is not None else "")
    body = ["### Report half", "", *tables["report"][0], "",
            f"Per env (report half): mean detected share over its fault cells{visible_note}; held-out nominal false "
            "alarms pooled over its policies (Clopper-Pearson 95 % interval).", "", *tables["report"][1], "",
            "### Design half (used to tune methods; not evidence of generalisation)", "",
            *tables["design"][0], "", *tables["design"][1]]
    return "\n".join(head + body)


def render_design_choice(data: dict) -> str:
    """The alarm redesign's candidates on the panel's design half (``docs/data/alarm-design.json``, written by
    ``docs/data/panel/variants.py``): one row per detector, the chosen default in bold.

    Example:
        >>> row = dict(detector="v2 all", options={}, cells=2, mean_detected=0.75, below_half=1, median_delay=2.0,
        ...            false_alarms=[1, 40], worst_pair=["pusher/random-0", 1, 20])
        >>> render_design_choice({"rows": [row], "default": "v2 all", "config": {"pairs": 3}}).splitlines()[2]
        '| **v2 all** (the default) | – | 2 | 75 % | 1 | 2 | 1/40 (0–13 %) | 1/20 (pusher/random-0) |'
        >>> row.update(visible_cells=1, visible_mean_detected=0.5, visible_below_half=0)
        >>> render_design_choice({"rows": [row], "default": "v2 all", "config": {"pairs": 3}}).splitlines()[2]
        '| **v2 all** (the default) | – | 2 | 75 % | 1 | 50.0 % | 0 of 1 | 2 | 1/40 (0–13 %) | 1/20 (pusher/random-0) |'
    """
    visible = "visible_mean_detected" in data["rows"][0]
    extra = (" mean detected, visible cells | visible cells below 50 % |", "---|---|") if visible else ("", "")
    lines = ["| detector | options | cells | mean detected | cells below 50 % |" + extra[0] + " median delay | "
             "held-out false alarms | worst pair |", "|---|---|---|---|---|" + extra[1] + "---|---|---|"]
    for row in data["rows"]:
        name = f"**{row['detector']}** (the default)" if row["detector"] == data["default"] else row["detector"]
        options = ", ".join(f"{k}={'+'.join(str(x) for x in v)}" for k, v in row["options"].items()) or "–"
        k, n = row["false_alarms"]
        lo, hi = clopper_pearson(k, n)
        delay = "–" if row["median_delay"] is None else f"{row['median_delay']:g}"
        pair, worst, episodes = row["worst_pair"]
        shown = (f" {100 * row['visible_mean_detected']:.1f} % | {row['visible_below_half']} of "
                 f"{row['visible_cells']} |") if visible else ""
        lines.append(f"| {name} | {options} | {row['cells']} | {100 * row['mean_detected']:.0f} % | "
                     f"{row['below_half']} |{shown} {delay} | {k}/{n} ({100 * lo:.0f}–{100 * hi:.0f} %) | "
                     f"{worst}/{episodes} ({pair}) |")
    return "\n".join(lines) + f"\n\n{data['config']['pairs']} (env, policy) pairs of the design half."


def render_calibration_size(data: dict) -> str:
    """The same panel measured at several calibration-set sizes (``data["runs"]``: panel data files, each with its
    ``calibration`` episodes per pair): per half, detector and size, the mean detected share over every cell and over
    the visible ones, the visible cells detected in fewer than half their episodes, and the held-out nominal false
    alarms pooled over the pairs (Clopper-Pearson 95 % interval).

    Example:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> d = Path(tempfile.mkdtemp())
        >>> rows = [dict(env="e", policy="p", detector="m", cell="f", half="report", episodes=10, detected=0.4),
        ...         dict(env="e", policy="p", detector="m", cell="nominal", false_alarms=1, episodes=20)]
        >>> vis = [dict(env="e", policy="p", cell="f", visibility=0.9)]
        >>> _ = (d / "p.json").write_text(json.dumps(dict(rows=rows, visibility=vis, visibility_threshold=0.5)))
        >>> text = render_calibration_size(dict(_data_dir=str(d), runs=[dict(file="p.json", calibration=40)],
        ...                                     detectors=["m"], command="c"))
        >>> text.splitlines()[2]
        '| report | m | 40 | 1 | 40 % | 40 % | 1 of 1 | 1/20 (0–25 %) |'
    """
    out = ["| half | detector | calibration episodes per pair | cells | mean detected | mean detected, visible cells | "
           "visible cells below 50 % | held-out false alarms |", "|---|---|---|---|---|---|---|---|"]
    panels = [(run["calibration"], json.loads((Path(data["_data_dir"]) / run["file"]).read_text()))
              for run in data["runs"]]
    runs = [(size, panel, _visibility_index(panel) or {}) for size, panel in panels]
    for half in ("report", "design"):
        for detector in data["detectors"]:
            for size, panel, visibility in runs:
                own = [r for r in panel["rows"] if r["detector"] == detector]
                cells = [r for r in own if r.get("half") == half and r.get("episodes")]
                visible = [r["detected"] for r in cells if _is_visible(visibility, r)]
                out.append(f"| {half} | {detector} | {size} | {len(cells)} | {_mean([r['detected'] for r in cells])} "
                           f"| {_mean(visible)} | {sum(v < 0.5 for v in visible)} of {len(visible)} | "
                           f"{_pooled_false_alarms([r for r in own if r['cell'] == 'nominal'])} |")
    return "\n".join(out) + f"\n\n*Generated from `docs/data/{data.get('_name', 'NAME')}.json` and the panel files it " \
                            f"names: {data['command']}.*"


def render_model_size(data: dict) -> str:
    """The same panel pairs under two PEDMs (``data["rows"]``, each row with its ``run``; ``data["config"]["runs"]``
    the sizes of each run): per half, env, detector and run, the PEDM's nominal prediction error (median over the
    env's policies of ``data["prediction_error"]``), the mean detected share over the visible cells (the source
    panel's oracle), those below 50 % and the pooled held-out false alarms.

    Example:
        >>> rows = [dict(env="e", policy="p", detector="m", cell="f", half="report", episodes=10, detected=0.4,
        ...              run="panel"),
        ...         dict(env="e", policy="p", detector="m", cell="nominal", false_alarms=1, episodes=20, run="panel")]
        >>> data = dict(rows=rows, detectors=["m"], command="c", visibility_threshold=0.5,
        ...             visibility=[dict(env="e", policy="p", cell="f", visibility=0.9)],
        ...             prediction_error=[dict(env="e", policy="p", run="panel", error=0.61)],
        ...             config=dict(runs=dict(panel=dict(hidden=[64, 64], members=5, train=20))))
        >>> render_model_size(data).splitlines()[2]
        '| report | e | m | 5 × 64×64, 20 episodes | 0.61 | 40 % | 1 of 1 | 1/20 (0–25 %) |'
    """
    visibility = _visibility_index(data) or {}
    out = ["| half | env | detector | PEDM (members × hidden, training episodes) | nominal prediction error | "
           "mean detected, visible cells | visible cells below 50 % | held-out false alarms |",
           "|---|---|---|---|---|---|---|---|"]
    envs = sorted({r["env"] for r in data["rows"]})
    for half in ("report", "design"):
        for env in envs:
            for detector in data["detectors"]:
                for run, size in data["config"]["runs"].items():
                    own = [r for r in data["rows"] if (r["env"], r["detector"], r["run"]) == (env, detector, run)]
                    visible = [r["detected"] for r in own if r.get("half") == half and r.get("episodes")
                               and _is_visible(visibility, r)]
                    errors = sorted(e["error"] for e in data["prediction_error"] if (e["env"], e["run"]) == (env, run))
                    model = f"{size['members']} × {'×'.join(map(str, size['hidden']))}, {size['train']} episodes"
                    error = f"{errors[len(errors) // 2]:.2f}" if errors else "–"
                    out.append(f"| {half} | {env} | {detector} | {model} | {error} | {_mean(visible)} | "
                               f"{sum(v < 0.5 for v in visible)} of {len(visible)} | "
                               f"{_pooled_false_alarms([r for r in own if r['cell'] == 'nominal'])} |")
    return "\n".join(out) + f"\n\n*Generated from `docs/data/{data.get('_name', 'NAME')}.json`: {data['command']}.*"


def render_visibility_rules(data: dict) -> str:
    """The panel's cells visible under the oracle's two reductions over the dimensions (``data["cells"]``: per
    cell ``visibility_max`` and ``visibility_rms``), beside the detector rows of the panel file
    ``data["config"]["panel_file"]``: per half and env, the cells visible by each rule (an rms-visible cell is
    max-visible too), and the monitor's mean detected share on each set, with the env's nominal prediction error (median over its policies of
    ``data["prediction_error"]``); then, per detector, the same over every env.

    Example:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> d = Path(tempfile.mkdtemp())
        >>> rows = [dict(env="e", policy="p", detector="monitor", cell=c, half="report", episodes=10, detected=x)
        ...         for c, x in (("f", 0.4), ("g", 1.0))]
        >>> _ = (d / "p.json").write_text(json.dumps(dict(rows=rows, detectors=["monitor"], visibility_threshold=0.5)))
        >>> cells = [dict(env="e", policy="p", cell="f", visibility_max=0.9, visibility_rms=0.1),
        ...          dict(env="e", policy="p", cell="g", visibility_max=1.0, visibility_rms=0.8)]
        >>> text = render_visibility_rules(dict(_data_dir=str(d), cells=cells, config=dict(panel_file="p.json"),
        ...                                     command="c"))
        >>> text.splitlines()[2]
        '| report | e | – | 2 | 2 | 1 | 70 % · 1 | 100 % · 0 |'
    """
    panel = json.loads((Path(data["_data_dir"]) / data["config"]["panel_file"]).read_text())
    threshold = panel["visibility_threshold"]
    rules = {(c["env"], c["policy"], c["cell"]): ((c["visibility_max"] or 0) >= threshold,
                                                  (c["visibility_rms"] or 0) >= threshold) for c in data["cells"]}

    def line(label: list[str], cells: list[dict]) -> str:
        sets = [[r for r in cells if rules[r["env"], r["policy"], r["cell"]][i]] for i in (0, 1)]
        shares = [f"{_mean([r['detected'] for r in s])} · {sum(r['detected'] < 0.5 for r in s)}" for s in sets]
        return "| " + " | ".join([*label, str(len(cells)), str(len(sets[0])), str(len(sets[1])), *shares]) + " |"

    measured = [r for r in panel["rows"] if r["cell"] != "nominal" and r.get("episodes")
                and (r["env"], r["policy"], r["cell"]) in rules]
    errors = {}
    for e in data.get("prediction_error", []):
        errors.setdefault(e["env"], []).append(e["error"])

    def error(env: str) -> str:
        values = sorted(errors.get(env, []))
        return f"{values[len(values) // 2]:.2f}" if values else "–"

    out = ["| half | env | nominal prediction error | cells | visible (max) | visible (rms) | monitor on max-visible: "
           "mean detected · cells below 50 % | on rms-visible |", "|---|---|---|---|---|---|---|---|"]
    for half in ("report", "design"):
        own = [r for r in measured if r["detector"] == "monitor" and r["half"] == half]
        out += [line([half, env, error(env)], [r for r in own if r["env"] == env])
                for env in sorted({r["env"] for r in own})]
    out += ["", "| half | detector | cells | visible (max) | visible (rms) | mean detected · cells below 50 %, "
            "max-visible | rms-visible |", "|---|---|---|---|---|---|---|"]
    for half in ("report", "design"):
        out += [line([half, d], [r for r in measured if r["detector"] == d and r["half"] == half])
                for d in panel["detectors"]]
    return "\n".join(out) + f"\n\n*Generated from `docs/data/{data.get('_name', 'NAME')}.json` and " \
                            f"`docs/data/{data['config']['panel_file']}`: {data['command']}.*"
