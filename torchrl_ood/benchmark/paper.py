"""The paper's published numbers, to print beside ours: Tables 1–5 and the appendix's per-disturbance Table 7.

Table 7 (``paper_table7.csv``, a copy of the appendix table: AUROC / AP / FPR95 of nine detectors per
environment, disturbance and severity, ``avgs`` = mean over the five disturbances) gives the per-disturbance
figures; Tables 1–5 are transcribed from the paper's text. Our tasks map to the paper's environments by name. The
paper has no dm-control task: a dm-control task is shown beside the paper's figure for the MuJoCo task of the same
kind (dm-cartpole beside the paper's Cartpole), labelled as such in the tables, and Table 3's CartPole (the discrete gym CartPole of the sensor
benchmark) is compared with our InvertedPendulum-v5 ``cartpole``, so read those columns as indicative only.

Example:
    >>> from torchrl_ood.benchmark.paper import paper_auroc
    >>> paper_auroc("cartpole", "PEDM", "severe")
    0.96
    >>> paper_auroc("halfcheetah", "PEDM", "minor"), paper_row("halfcheetah", "PEDM", "minor")["auroc"]  # Table 1, 7
    (0.53, 0.54)
    >>> paper_auroc("cartpole", "PEDM", "severe", "force"), paper_auroc("cartpole", "PEDM", "severe", "action_offset")
    (1.0, None)
"""
from __future__ import annotations

import csv
import functools
from pathlib import Path

#: our task -> the paper's semantic-suite environment (Tables 1, 2, 4, 5, 7)
#: (reacher3d is our seven-joint 3-D arm, the paper's Reacher as it was; reacher is gymnasium's planar two-link arm)
SEMANTIC_ENV = {"cartpole": "Cartpole", "halfcheetah": "HalfCheetah", "pusher": "Pusher", "reacher": "Reacher",
                "reacher3d": "Reacher", "dm-cartpole": "Cartpole", "dm-cheetah": "HalfCheetah", "dm-reacher": "Reacher"}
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
#: Tables 1 (minor) and 2 (severe) as printed: AUROC averaged over the disturbances, per detector. Table 7's
#: ``avgs`` rows agree with them except HalfCheetah PEDM minor (Table 7: 0.54; Table 1: 0.53, which is also the
#: rounded mean of Table 7's four per-disturbance values); the averages shown beside ours are these printed ones.
TABLE12 = {
    "minor": {
        "Cartpole": {"GAUSSIAN": 0.27, "GMM": 0.25, "IFOREST": 0.23, "KNN": 0.27, "KNN+": 0.29, "LSTM": 0.35,
                     "LSTM+": 0.30, "RIQN": 0.46, "PEDM": 0.55},
        "HalfCheetah": {"GAUSSIAN": 0.48, "GMM": 0.47, "IFOREST": 0.47, "KNN": 0.50, "KNN+": 0.50, "LSTM": 0.49,
                        "LSTM+": 0.50, "RIQN": 0.47, "PEDM": 0.53},
        "Pusher": {"GAUSSIAN": 0.23, "GMM": 0.32, "IFOREST": 0.25, "KNN": 0.44, "KNN+": 0.44, "LSTM": 0.29,
                   "LSTM+": 0.27, "RIQN": 0.25, "PEDM": 0.58},
        "Reacher": {"GAUSSIAN": 0.43, "GMM": 0.42, "IFOREST": 0.39, "KNN": 0.60, "KNN+": 0.55, "LSTM": 0.31,
                    "LSTM+": 0.31, "RIQN": 0.40, "PEDM": 0.47},
    },
    "severe": {
        "Cartpole": {"GAUSSIAN": 0.39, "GMM": 0.48, "IFOREST": 0.42, "KNN": 0.49, "KNN+": 0.65, "LSTM": 0.55,
                     "LSTM+": 0.64, "RIQN": 0.55, "PEDM": 0.96},
        "HalfCheetah": {"GAUSSIAN": 0.69, "GMM": 0.75, "IFOREST": 0.76, "KNN": 0.92, "KNN+": 0.93, "LSTM": 0.84,
                        "LSTM+": 0.84, "RIQN": 0.67, "PEDM": 0.93},
        "Pusher": {"GAUSSIAN": 0.58, "GMM": 0.71, "IFOREST": 0.57, "KNN": 0.80, "KNN+": 0.81, "LSTM": 0.59,
                   "LSTM+": 0.68, "RIQN": 0.42, "PEDM": 0.85},
        "Reacher": {"GAUSSIAN": 0.50, "GMM": 0.66, "IFOREST": 0.49, "KNN": 0.78, "KNN+": 0.76, "LSTM": 0.55,
                    "LSTM+": 0.57, "RIQN": 0.46, "PEDM": 0.90},
    },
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
    """The paper's AUROC for the same cell, or None where the paper has none (averages: Tables 1 and 2 as printed)."""
    if scenario is None and severity in TABLE12:
        return TABLE12[severity].get(SEMANTIC_ENV.get(task), {}).get(detector)
    row = paper_row(task, detector, severity, scenario)
    return None if row is None else row["auroc"]
