"""The paper's published numbers, to print beside ours: Tables 1–5 and the appendix's per-disturbance Table 7.

Table 7 (``paper_table7.csv``, a copy of the appendix table: AUROC / AP / FPR95 of nine detectors per
environment, disturbance and severity, ``avgs`` = mean over the five disturbances) gives Tables 1 and 2; the
others are transcribed from the paper's text. Our tasks map to the paper's environments by name; the dm-control
tasks map to the gymnasium task they stand in for, and Table 3's CartPole (the discrete gym CartPole of the sensor
benchmark) is compared with our InvertedPendulum-v5 ``cartpole``, so read those columns as indicative only.

Example:
    >>> from torchrl_ood.benchmark.paper import paper_auroc
    >>> paper_auroc("cartpole", "PEDM", "severe")
    0.96
    >>> paper_auroc("cartpole", "PEDM", "severe", "force"), paper_auroc("cartpole", "PEDM", "severe", "action_offset")
    (1.0, None)
"""
from __future__ import annotations

import csv
import functools
from pathlib import Path

#: our task -> the paper's semantic-suite environment (Tables 1, 2, 4, 5, 7)
SEMANTIC_ENV = {"cartpole": "Cartpole", "halfcheetah": "HalfCheetah", "pusher": "Pusher", "reacher": "Reacher",
                "dm-cartpole": "Cartpole", "dm-cheetah": "HalfCheetah", "dm-reacher": "Reacher"}
#: our task -> the sensor benchmark's environment (Table 3)
SENSOR_ENV = {"cartpole": "CartPole", "halfcheetah": "HalfCheetah", "hopper": "Hopper", "walker2d": "Walker",
              "ant": "Ant"}
#: our scenario -> the appendix table's disturbance name (the appendix lists no per-disturbance action offset)
TABLE7_DISTURBANCE = {"body_mass": "bm_factor", "action_factor": "act_factor", "action_noise": "act_noise",
                      "force": "force_vector"}

#: Tables 1 and 2, first row: the policy's reward change under the disturbances (fractions)
REWARD_CHANGE = {
    "minor": {"Cartpole": 0.0, "HalfCheetah": 0.0, "Pusher": -0.01, "Reacher": -0.01},
    "severe": {"Cartpole": -0.02, "HalfCheetah": -0.15, "Pusher": -0.09, "Reacher": 0.12},
}
#: Table 3 ("ours" rows): (AUROC, reward) per sensor scenario; "nominal" has the nominal reward only
TABLE3 = {
    "CartPole": {"nominal": (None, 500), "sensor_noise": (1.00, 311), "sensor_shutdown": (0.89, 296),
                 "sensor_calibration": (0.96, 381), "sensor_drift": (0.57, 468), "average": (0.85, 364)},
    "Ant": {"nominal": (None, 3293), "sensor_noise": (1.00, 1882), "sensor_shutdown": (0.99, 1863),
            "sensor_calibration": (1.00, 2221), "sensor_drift": (0.87, 3173), "average": (0.97, 2285)},
    "HalfCheetah": {"nominal": (None, 2824), "sensor_noise": (0.99, 2011), "sensor_shutdown": (0.99, 1003),
                    "sensor_calibration": (0.96, 2164), "sensor_drift": (0.65, 2807), "average": (0.90, 1996)},
    "Hopper": {"nominal": (None, 2658), "sensor_noise": (1.00, 1320), "sensor_shutdown": (0.99, 1244),
               "sensor_calibration": (0.95, 1558), "sensor_drift": (0.77, 2599), "average": (0.93, 1680)},
    "Walker": {"nominal": (None, 2238), "sensor_noise": (1.00, 1511), "sensor_shutdown": (0.99, 1095),
               "sensor_calibration": (0.93, 1413), "sensor_drift": (0.63, 2217), "average": (0.89, 1559)},
}
#: Table 4: severe-average AUROC per scoring technique (our detector names)
TABLE4 = {
    "PEDM-var": {"Cartpole": 0.49, "HalfCheetah": 0.70, "Pusher": 0.74, "Reacher": 0.48},
    "PEDM-pdf": {"Cartpole": 0.95, "HalfCheetah": 0.84, "Pusher": 0.81, "Reacher": 0.87},
    "PEDM-cdf": {"Cartpole": 0.95, "HalfCheetah": 0.85, "Pusher": 0.80, "Reacher": 0.87},
    "PEDM": {"Cartpole": 0.96, "HalfCheetah": 0.93, "Pusher": 0.85, "Reacher": 0.89},
}
#: Table 5: PEDM's severe-average F1 per threshold rule (our rule names: max, k_max = 1.5 x max, mean)
TABLE5 = {
    "max": {"Cartpole": 0.92, "HalfCheetah": 0.60, "Pusher": 0.75, "Reacher": 0.82},
    "k_max": {"Cartpole": 0.91, "HalfCheetah": 0.53, "Pusher": 0.74, "Reacher": 0.80},
    "mean": {"Cartpole": 0.62, "HalfCheetah": 0.83, "Pusher": 0.71, "Reacher": 0.78},
}


@functools.lru_cache(maxsize=1)
def table7() -> dict[tuple[str, str, str, str], dict]:
    """The appendix table keyed by (environment, disturbance, severity, detector): auroc, ap, fpr95, reward."""
    rows = {}
    with open(Path(__file__).with_name("paper_table7.csv")) as f:
        for r in csv.DictReader(f):
            env = r["env"].removeprefix("MJ").removesuffix("-v0")
            rows[env, r["disturbance"], r["severity"], r["detector"]] = {
                "auroc": float(r["auroc"]), "ap": float(r["ap"]), "fpr95": float(r["fpr95"]),
                "reward": float(r["policy_reward"])}
    return rows


def paper_row(task: str, detector: str, severity: str, scenario: str | None = None) -> dict | None:
    """The appendix's numbers for one of our (task, detector, severity, scenario); ``scenario=None``: the average."""
    disturbance = "avgs" if scenario is None else TABLE7_DISTURBANCE.get(scenario)
    env = SEMANTIC_ENV.get(task)
    if env is None or disturbance is None:
        return None
    return table7().get((env, disturbance, severity, detector))


def paper_auroc(task: str, detector: str, severity: str, scenario: str | None = None) -> float | None:
    """The paper's AUROC for the same cell, or None where the paper has none."""
    row = paper_row(task, detector, severity, scenario)
    return None if row is None else row["auroc"]
