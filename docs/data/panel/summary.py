"""Summary lines of the panel's committed data, per half and detector: over every cell, and over the visible ones.

usage: summary.py [docs/data/panel.json]

Each line: cells, mean detected share, cells below 50 %, median of the cells' median delays, mean AUROC; the
held-out nominal false alarms are pooled over every (env, policy), with their Clopper-Pearson 95 % interval. A cell
is visible when its oracle visibility (``visibility`` rows) reaches the file's ``visibility_threshold``.
"""
import json
import statistics
import sys

from torchrl_ood.metrics import clopper_pearson


def line(rows: list[dict]) -> str:
    detected = [r["detected"] for r in rows]
    delays = [r["median_delay"] for r in rows if r["median_delay"] is not None]
    aurocs = [r["auroc"] for r in rows if r.get("auroc") is not None]
    return (f"cells {len(rows):3d}  mean detected {sum(detected) / len(detected):.3f}  below 50 %: "
            f"{sum(d < 0.5 for d in detected):3d}  median delay {statistics.median(delays) if delays else None}  "
            f"mean AUROC {sum(aurocs) / len(aurocs):.3f}")


def main(path: str) -> None:
    data = json.load(open(path))
    visible = {(v["env"], v["policy"], v["cell"]) for v in data.get("visibility", [])
               if v["visibility"] is not None and v["visibility"] >= data["visibility_threshold"]}
    for half in ("report", "design"):
        for detector in data["detectors"]:
            rows = [r for r in data["rows"] if r["detector"] == detector and r.get("half") == half
                    and r.get("detected") is not None]
            nominal = [r for r in data["rows"] if r["detector"] == detector and r["cell"] == "nominal"]
            k, n = sum(r["false_alarms"] for r in nominal), sum(r["episodes"] for r in nominal)
            low, high = clopper_pearson(k, n)
            seen = [r for r in rows if (r["env"], r["policy"], r["cell"]) in visible]
            print(f"{half:6s} {detector:18s} all: {line(rows)}  held-out FA {k}/{n} "
                  f"({100 * low:.1f}-{100 * high:.1f} %)")
            print(f"{half:6s} {detector:18s} visible: {line(seen)}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/data/panel.json")
