"""The paper's Figs. 1–4 on the results page, drawn from the committed benchmark records by ``docs-pages``.

The block's data file (``docs/data/NAME.json``) names in ``figures`` the task of each figure (the paper's: Pusher,
HalfCheetah, Reacher, Reacher) and in ``paper`` what the paper's figure shows. Each figure is drawn by
:mod:`torchrl_ood.benchmark.plots` from a plain-data series of the task's record (``docs/data/benchmark/TASK.json``):
Fig. 1 from the record's ``fig1`` artifact, Figs. 2 and 3 from the rows' ROC curves
(:func:`~torchrl_ood.benchmark.plots.roc_curves`, on :func:`~torchrl_ood.benchmark.plots.roc_setting`), Fig. 4 from the
force sweep's rows (:func:`~torchrl_ood.benchmark.plots.magnitude_sweep`). The SHA-256 of that series is the SVG's
stamp: ``docs-pages --check`` compares the data a figure was drawn from, not the SVG bytes (those change with the
matplotlib version and its fonts), and redraws a figure only when its data changed.

Example:
    >>> fig = figure_series(2, {"task": "t", "rows": []})
    >>> fig["title"], fig["series"]
    ('Fig. 2 — t, force-severe: ROC per dynamics model', [])
"""
from __future__ import annotations

import hashlib
import json
import statistics
from pathlib import Path

from torchrl_ood.apps.docs_pages import PageFile, Rendered
from torchrl_ood.benchmark import plots

def figure_series(number: int, record: dict) -> dict:
    """The title and the plain data of Fig. ``number`` drawn from a task's committed ``record``."""
    task = record["task"]
    if number == 1:
        return {"title": plots.TITLES[1].format(**record["fig1"]), "series": record["fig1"]}
    if number == 4:
        return {"title": plots.TITLES[4].format(task=task), "series": plots.magnitude_sweep(record["rows"], task)}
    condition, labels = plots.roc_setting(number)
    return {"title": plots.TITLES[number].format(task=task, condition=condition),
            "series": plots.roc_curves(record["rows"], labels, condition)}


def figure_stamp(figure: dict) -> str:
    """The stamp of a figure: the SHA-256 of its title and series (what the SVG is drawn from).

    Example:
        >>> figure_stamp({"title": "t", "series": []})[:33]
        'torchrl-ood figure data sha256 75'
    """
    digest = hashlib.sha256(json.dumps(figure, sort_keys=True).encode()).hexdigest()
    return f"torchrl-ood figure data sha256 {digest}"


def draw(number: int, figure: dict, path: Path) -> Path:
    """Fig. ``number`` (:func:`figure_series`) drawn to ``path``, stamped."""
    stamp = figure_stamp(figure)
    if number == 1:
        return plots.particle_figure(figure["series"], path, stamp)
    if number == 4:
        return plots.magnitude_figure(figure["series"], path, stamp)
    return plots.roc_figure(figure["series"], figure["title"], path, stamp)


def _particles(series: dict) -> str:
    onset, score, traces = series["onset"], series["score"], series["particles"]
    before, after = statistics.median(score[:onset]), statistics.median(score[onset:])
    rising = sum(statistics.median(t[onset:]) > statistics.median(t[:onset]) for t in traces)
    spread = [max(t[i] for t in traces) / max(min(t[i] for t in traces), 1e-12) for i in range(len(score))]
    peak = max(range(onset), key=score.__getitem__)
    return (f"one episode of the cell (env seed {series['seed']}, the first of its episodes), the force from step "
            f"{onset} of {len(score)}; the score's median is {before:.2g} before the onset and {after:.2g} after it "
            f"(× {after / before:.0f}), its largest value before the onset {score[peak]:.2g} (step {peak}); "
            f"{rising} of the {len(traces)} particle traces drawn have a higher median error after the onset than "
            f"before; they spread over a factor of {statistics.median(spread[:onset]):.0f} (median over steps of "
            f"largest / smallest) before the onset and {statistics.median(spread[onset:]):.1f} after it.")


def _roc(curves: list[dict]) -> str:
    ranked = sorted(curves, key=lambda c: -c["auroc"])
    paper = next(c["label"] for c in curves if c["detector"] == "PEDM")
    verdict = "the paper's best too" if ranked[0]["detector"] == "PEDM" else f"the paper's best is {paper}"
    below = "; every curve is below the diagonal (AUROC < 0.5)" if ranked[0]["auroc"] < 0.5 else ""
    aurocs = ", ".join(f"{c['label']} {c['auroc']:.2f}" for c in ranked)
    return f"AUROC: {aurocs}; best: {ranked[0]['label']} ({verdict}){below}."


def _sweep(series: dict) -> str:
    at = {round(m, 6): i for i, m in enumerate(series["magnitudes"])}
    pedm, returns = series["auroc"]["PEDM"], series["return"]
    best = max(series["auroc"], key=lambda d: series["auroc"][d][at[1.0]] or 0)
    minor = at.get(round((series["minor"] or 0) / series["severe"], 6))
    none = returns[at[0.0]]
    change = max(abs(r - none) for r in returns) / max(abs(none), 1e-12)
    return (f"PEDM's AUROC is {pedm[at[0.0]]:.2f} with no force, "
            + (f"{pedm[minor]:.2f} at the minor force, " if minor is not None else "")
            + f"{pedm[at[1.0]]:.2f} at the severe one and {pedm[-1]:.2f} at {series['magnitudes'][-1]:g} × severe; "
            f"best at the severe force: {best} ({series['auroc'][best][at[1.0]]:.2f}); the mean return is "
            f"{none:.2f} with no force and moves by at most {100 * change:.0f} % of it over the sweep "
            f"({min(returns):.2f} to {max(returns):.2f}).")


def ours(number: int, series) -> str:
    """One sentence on what our Fig. ``number`` shows, from its series (:func:`figure_series`).

    Example:
        >>> ours(3, [dict(detector="PEDM", label="min", auroc=0.7), dict(detector="X", label="mean", auroc=0.6)])
        "AUROC: min 0.70, mean 0.60; best: min (the paper's best too)."
    """
    return _particles(series) if number == 1 else _sweep(series) if number == 4 else _roc(series)


def render_figures(data: dict) -> Rendered:
    """The figures of ``data["figures"]`` ({number: task}) with the paper's and our caption, each an SVG under
    ``docs/img/`` stamped with the SHA-256 of its data."""
    records = {}
    parts, files = [], []
    for number, task in sorted((int(n), t) for n, t in data["figures"].items()):
        if task not in records:
            records[task] = json.loads((Path(data["_data_dir"]) / "benchmark" / f"{task}.json").read_text())
        figure = figure_series(number, records[task])
        path = f"img/results-fig{number}-{task}.svg"
        files.append(PageFile(path, figure_stamp(figure), lambda p, n=number, f=figure: draw(n, f, p)))
        parts.append(f"### {figure['title']}\n\n![{figure['title']}]({path})\n\n"
                     f"**The paper:** {data['paper'][str(number)]}\n\n**Ours:** {ours(number, figure['series'])}")
    parts.append(f"*Generated from `docs/data/{data['_name']}.json` and the records it names "
                 f"({', '.join(f'`docs/data/benchmark/{t}.json`' for t in records)}): {data['command']} "
                 f"({data['machine']}, {data['date']}).*")
    return Rendered("\n\n".join(parts), tuple(files))
