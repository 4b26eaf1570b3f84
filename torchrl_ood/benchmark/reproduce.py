"""Does a recollected benchmark record reproduce a committed one? Seeds exactly, metrics within measured tolerances.

A float32 policy stepping a chaotic simulator with early termination does not give bit-identical episodes on two
CPUs (or with another batch composition on one CPU): an episode that ends one step earlier shifts every metric a
little. So a reproduction is a statement with a tolerance: :func:`deviations` gives, per metric, the largest
difference between two records' rows (absolute for values within ±1, relative beyond), and
:data:`TOLERANCES` bounds it per metric family. The tolerances are about five times the spread measured between the
machine that made the committed reference (2 cores, CPU model not recorded) and an AMD EPYC, and between batch compositions on one machine (``docs/data/reference/spread.json``,
made by ``python docs/data/reference/measure_spread.py``); on the tiny reference cell the alarm statistics are not
reproducible across machines at all (see :data:`TOLERANCES`), so only their keys are compared there.

Example:
    >>> a = {"rows": [{"condition": "nominal", "detector": "KNN", "auroc": 0.50, "return": 190.0}]}
    >>> b = {"rows": [{"condition": "nominal", "detector": "KNN", "auroc": 0.52, "return": 200.0}]}
    >>> deviations(a, b)
    {'auroc': 0.02, 'return': 0.05}
"""
from __future__ import annotations

import math

#: the largest deviation (see :func:`deviations`) a recollection may show against a committed record, per metric
#: family: about five times the largest spread measured (docs/data/reference/spread.json: AUROC / AP 0.0021, return
#: 0.6 %, transitions 0.6 %, ood_share 0.33 %). ``None``: not compared in value. The alarm family (thresholds and
#: alarm statistics) is one: a threshold that is the maximum over one validation episode's scores moved by up to
#: 46 % between the two machines and between batch compositions on one machine, flipping whole episodes' alarms.
TOLERANCES = {"rank": 0.01, "rate": 0.02, "return": 0.03, "count": 0.03, "alarm": None, "exact": 0.0}
_FAMILY = {"auroc": "rank", "ap": "rank", "fpr95": "rank", "ood_share": "rate", "return": "return",
           "return_change": "return", "transitions": "count", "alarms": "alarm", "thresholds": "alarm"}
# wall times, and the ROC curve, whose thinned point count varies with ties (AUROC and FPR95 summarise it)
_SKIPPED = ("fit_s", "score_s", "roc")


def family(metric: str) -> str:
    """The tolerance family of a metric path such as ``"auroc"`` or ``"alarms.max.detected_share"``.

    Example:
        >>> family("auroc"), family("alarms.max.detected_share"), family("episodes")
        ('rank', 'alarm', 'exact')
    """
    return _FAMILY.get(metric.partition(".")[0], "exact")


def _deviation(a: float, b: float) -> float:
    if math.isnan(a) and math.isnan(b):
        return 0.0
    if math.isinf(a) or math.isinf(b):
        return 0.0 if a == b else math.inf
    return abs(a - b) / max(1.0, abs(b))


def _walk(ours, committed, path: str, out: dict) -> None:
    if isinstance(committed, dict):
        if set(ours) != set(committed):
            raise ValueError(f"{path or 'row'}: keys differ: {sorted(set(ours) ^ set(committed))}")
        for key in committed:
            if key not in _SKIPPED:
                _walk(ours[key], committed[key], f"{path}.{key}" if path else key, out)
    elif isinstance(committed, list):
        if len(ours) != len(committed):
            raise ValueError(f"{path}: {len(ours)} values against {len(committed)}")
        for a, b in zip(ours, committed):
            _walk(a, b, path, out)
    elif isinstance(committed, (int, float)) and not isinstance(committed, bool):
        out[path] = round(max(out.get(path, 0.0), _deviation(float(ours), float(committed))), 12)
    elif ours != committed:
        raise ValueError(f"{path}: {ours!r} against {committed!r}")


def deviations(ours: dict, committed: dict) -> dict[str, float]:
    """The largest deviation per metric path over the rows of two records of the same conditions and detectors.

    Non-numeric fields (condition, detector, episode counts) must be equal: a ``ValueError`` names the first one
    that is not.
    """
    key = lambda row: (row["condition"], row["detector"])  # noqa: E731
    theirs = {key(row): row for row in committed["rows"]}
    mine = {key(row): row for row in ours["rows"]}
    if set(mine) != set(theirs):
        raise ValueError(f"rows differ: {sorted(set(mine) ^ set(theirs))}")
    out: dict[str, float] = {}
    for k, row in theirs.items():
        _walk(mine[k], row, "", out)
    return out


def out_of_tolerance(found: dict[str, float]) -> dict[str, tuple[float, float]]:
    """The metrics of ``found`` (from :func:`deviations`) above their family's tolerance, with that tolerance.

    Example:
        >>> out_of_tolerance({"auroc": 0.001, "return": 0.5, "thresholds.max": 0.4})
        {'return': (0.5, 0.03)}
    """
    limits = {m: TOLERANCES[family(m)] for m in found}
    return {m: (d, limits[m]) for m, d in found.items() if limits[m] is not None and d > limits[m]}
