"""Metrics on hand-built cases: thresholds, the relative-error epsilon, masks, aggregation."""
import numpy as np
import pytest

from fedrsu.fl.metric_sums import MetricSums, client_mean, personalized_summary, union
from fedrsu.sceneflow.metrics import METRIC_NAMES, REL_EPS, dynamic_mask, pair_metrics, point_metrics


def test_thresholds_are_strict_and_use_absolute_or_relative_error():
    gt = np.array([[2.0, 0, 0], [2.0, 0, 0], [0.5, 0, 0], [4.0, 0, 0]])
    err = np.array([[0.049, 0, 0], [0.099, 0, 0], [0.3, 0, 0], [0.301, 0, 0]])
    m = point_metrics(gt + err, gt)
    # p0 epe<.05; p1 rel .0495<.05; p2 rel .6; p3 rel .075 (accr only), epe>.3
    assert m["accs"] == pytest.approx(0.5)
    assert m["accr"] == pytest.approx(0.75)
    assert m["outliers"] == pytest.approx(0.5)  # p2 (rel .6) and p3 (epe .301); epe .3 itself is not > .3
    assert m["epe3d"] == pytest.approx((0.049 + 0.099 + 0.3 + 0.301) / 4)


def test_relative_epsilon_makes_any_error_on_a_static_point_an_outlier():
    gt = np.zeros((2, 3))
    pred = np.array([[1e-6, 0, 0], [0.0, 0, 0]])
    assert REL_EPS == 1e-10
    m = point_metrics(pred, gt)
    assert m["outliers"] == 0.5 and m["accs"] == 1.0  # accurate through the absolute threshold only
    loose = point_metrics(pred, gt, eps=1e-4)  # FlowStep3D / PointPWC-Net's eps: rel = 1e-6/1e-4 = 0.01
    assert loose["outliers"] == 0.0


def test_masks_restrict_points_and_valid_restricts_everything():
    gt = np.array([[1.0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 1.0, 0]])
    pred = np.array([[1.0, 0, 0], [0.2, 0, 0], [0, 0, 0], [0, 0.0, 0]])
    tracked = np.array([True, True, False, False])
    valid = np.array([True, True, True, False])
    m = pair_metrics(pred, gt, masks={"tracked": tracked, "valid": valid})
    assert m["epe3d"] == pytest.approx(0.2 / 3)  # valid points only
    assert m["epe3d_tracked"] == pytest.approx(0.1)
    assert m["epe3d_dyn"] == pytest.approx(0.0)  # the moving point 3 is invalid
    assert "epe3d_valid" not in m
    custom = pair_metrics(pred, gt, dynamic=np.array([False, True, False, False]))
    assert custom["epe3d_dyn"] == pytest.approx(0.2)


def test_empty_selection_gives_nan_which_sums_skip():
    gt = np.zeros((3, 3))
    m = pair_metrics(gt, gt)
    assert all(np.isnan(m[f"{k}_dyn"]) for k in METRIC_NAMES) and m["epe3d"] == 0.0
    sums = MetricSums()
    sums.add(m)
    sums.add(pair_metrics(np.zeros((1, 3)), np.array([[1.0, 0, 0]])))
    assert sums.counts["epe3d"] == 2 and sums.counts["epe3d_dyn"] == 1
    assert sums.means()["epe3d_dyn"] == pytest.approx(1.0)


def test_bad_shapes_are_reported():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        point_metrics(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="mask"):
        point_metrics(np.zeros((4, 3)), np.zeros((4, 3)), mask=np.ones(3, bool))


def test_dynamic_mask_threshold():
    assert dynamic_mask(np.array([[0.049, 0, 0], [0.05, 0, 0], [0, 0.3, 0.4]])).tolist() == [False, True, True]


def test_per_client_union_and_unweighted_client_mean_differ_as_defined():
    a, b = MetricSums(), MetricSums()
    a.add({"epe3d": 1.0, "accs": 0.0})
    for v in (2.0, 4.0, 6.0):
        b.add({"epe3d": v, "accs": 1.0})
    assert union([a, b]).means()["epe3d"] == pytest.approx(13 / 4)  # pairs pooled
    assert client_mean({"a": a, "b": b})["epe3d"] == pytest.approx((1.0 + 4.0) / 2)  # clients weigh the same
    restored = MetricSums.from_dict(union([a, b]).to_dict())
    assert restored.num_pairs == 4 and restored.means() == union([a, b]).means()


def test_personalized_summary_mean_std_and_improved_ratio():
    per = {"a": {"epe3d": 0.1, "accs": 0.9}, "b": {"epe3d": 0.3, "accs": 0.5}}
    local = {"a": {"epe3d": 0.2, "accs": 0.95}, "b": {"epe3d": 0.2, "accs": 0.4}}
    s = personalized_summary(per, local)
    assert s["epe3d_mean"] == pytest.approx(0.2) and s["epe3d_std"] == pytest.approx(0.1)
    assert s["epe3d_improved_ratio"] == 0.5 and s["accs_improved_ratio"] == 0.5
