"""Detection metrics (torchrl_ood.metrics) and the benchmark's cell metrics against hand-computed cases."""
import math

import pytest
import torch

from torchrl_ood import metrics
from torchrl_ood.benchmark.cell_metrics import nominal_cell_metrics, perturbed_cell_metrics, roc_points


def test_auroc_hand_case():
    # positives 0.35, 0.8 vs negatives 0.1, 0.4: 3 of 4 pairs ordered -> 0.75
    assert metrics.auroc(torch.tensor([0.1, 0.4, 0.35, 0.8]), torch.tensor([0, 0, 1, 1])) == pytest.approx(0.75)


def test_auroc_ties_count_half_and_single_class_is_nan():
    assert metrics.auroc(torch.tensor([0.5, 0.5]), torch.tensor([0, 1])) == pytest.approx(0.5)
    assert math.isnan(metrics.auroc(torch.tensor([0.1, 0.2]), torch.tensor([1, 1])))


def test_auroc_inf_score_ranks_above_every_finite_score():
    scores = torch.tensor([0.1, 0.2, float("inf"), 0.3])
    assert metrics.auroc(scores, torch.tensor([0, 0, 1, 1])) == pytest.approx(1.0)


def test_average_precision_hand_case():
    # ranked: 0.8 (pos) P=1, 0.4 (neg), 0.35 (pos) P=2/3 -> AP = (1 + 2/3) / 2
    ap = metrics.average_precision(torch.tensor([0.1, 0.4, 0.35, 0.8]), torch.tensor([0, 0, 1, 1]))
    assert ap == pytest.approx((1 + 2 / 3) / 2)


def test_fpr_at_95_tpr_hand_case():
    # every positive flagged needs threshold 0.2: flags 0.2, 0.3, 0.4, 0.5 -> negatives flagged: 0.3 of {0.1, 0.3}
    scores = torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5])
    assert metrics.fpr_at_tpr(scores, torch.tensor([0, 1, 0, 1, 1])) == pytest.approx(0.5)
    assert metrics.fpr_at_tpr(torch.tensor([0.1, 0.9]), torch.tensor([0, 1])) == 0.0


def test_f1_hand_case():
    # TP 1, FP 1, FN 1 -> precision = recall = 0.5
    assert metrics.f1(torch.tensor([1, 1, 0, 0]), torch.tensor([1, 0, 1, 0])) == pytest.approx(0.5)
    assert metrics.f1(torch.tensor([0, 0]), torch.tensor([1, 0])) == 0.0


@pytest.mark.parametrize("flags, onset, delay", [
    ([0, 0, 0, 1, 1], 1, 2),
    ([0, 1, 1, 1, 1], 1, 0),
    ([1, 0, 0, 0, 1], 2, 2),  # a flag before onset is a false alarm, not a detection
    ([1, 1, 0, 0, 0], 2, None),
])
def test_detection_delay_hand_cases(flags, onset, delay):
    assert metrics.detection_delay(torch.tensor(flags), onset) == delay


def test_episode_alarm_stats_hand_case():
    flags = [torch.tensor([0, 1, 0, 1, 1]), torch.tensor([0, 0, 0, 0]), torch.tensor([0, 0, 0])]
    stats = metrics.episode_alarm_stats(flags, [2, 1, None])
    assert stats["flag_rate_before"] == pytest.approx(1 / 6)   # before onset: [0,1] + [0] + [0,0,0]
    assert stats["flag_rate_after"] == pytest.approx(2 / 6)    # after: [0,1,1] + [0,0,0]
    assert stats["false_alarm_episodes"] == pytest.approx(1 / 3)
    assert stats["detected_share"] == pytest.approx(0.5)
    assert stats["median_delay"] == 1.0


def test_perturbed_cell_metrics_hand_case():
    scores = [torch.tensor([0.6, 0.1, 0.9, 0.8]), torch.tensor([0.2, 0.2, 0.3, 0.7])]
    labels = [torch.tensor([0, 0, 1, 1]), torch.tensor([0, 1, 1, 1])]
    m = perturbed_cell_metrics(scores, labels, [90.0, 70.0], {"max": 0.5, "mean": 0.15}, nominal_return=100.0)
    assert m["return_change"] == pytest.approx(-0.2)
    assert m["transitions"] == 8 and m["ood_share"] == pytest.approx(5 / 8)
    at_max = m["alarms"]["max"]
    assert at_max["false_alarms_per_episode"] == pytest.approx(0.5)  # one flag before onset in episode 0
    assert at_max["detected_share"] == 1.0 and at_max["median_delay"] == pytest.approx(1.0)  # delays 0 and 2
    assert at_max["f1"] == pytest.approx(2 * 3 / (2 * 3 + 1 + 2))  # TP 3, FP 1, FN 2
    at_mean = m["alarms"]["mean"]
    assert at_mean["median_delay"] == 0.0 and at_mean["false_alarms_per_episode"] == pytest.approx(1.0)
    assert m["roc"]["fpr"][0] == 0.0 and m["roc"]["tpr"][-1] == 1.0


def test_nominal_cell_metrics_counts_every_flag_as_false_alarm():
    m = nominal_cell_metrics([torch.tensor([0.1, 0.6]), torch.tensor([0.2, 0.3])], [5.0, 7.0], {"max": 0.5})
    assert m["alarms"]["max"] == {"false_alarms_per_episode": 0.5, "false_alarm_episodes": 0.5, "flag_rate": 0.25}
    assert m["return"] == 6.0


def test_roc_points_thinned_and_single_class_empty():
    scores, labels = torch.rand(5000), torch.rand(5000) > 0.5
    roc = roc_points(scores, labels, points=50)
    assert len(roc["fpr"]) <= 50 and roc["fpr"][0] == 0.0 and roc["fpr"][-1] == 1.0
    assert roc_points(scores, torch.zeros(5000, dtype=torch.bool)) == {"fpr": [], "tpr": []}
