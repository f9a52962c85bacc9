"""Tests of stepreg.metrics on hand-made cases with hand-computed numbers."""

import pytest
import torch

from stepreg.metrics import MetricAccumulator, disparity_metrics


def _f(x):
    return float(x)


def test_basic_numbers_by_hand():
    # 1 image, 2 x 4 pixels, gt 10 everywhere except one pixel at 100
    gt = torch.full((1, 1, 2, 4), 10.0)
    gt[0, 0, 1, 3] = 100.0
    pred = gt.clone()
    pred[0, 0, 0, 0] += 0.7  # > 0.5 only
    pred[0, 0, 0, 1] -= 1.5  # > 0.5, > 1
    pred[0, 0, 0, 2] += 3.5  # > 0.5, 1, 2, 3 and > 5 % of 10 -> D1
    pred[0, 0, 1, 3] += 4.0  # > 3 but < 5 % of 100 -> not D1
    m = disparity_metrics(pred, gt, edge_threshold=None)
    assert _f(m["epe"]) == pytest.approx((0.7 + 1.5 + 3.5 + 4.0) / 8)
    assert _f(m["bad0.5"]) == pytest.approx(100 * 4 / 8)
    assert _f(m["bad1"]) == pytest.approx(100 * 3 / 8)
    assert _f(m["bad2"]) == pytest.approx(100 * 2 / 8)
    assert _f(m["bad3"]) == pytest.approx(100 * 2 / 8)
    assert _f(m["d1"]) == pytest.approx(100 * 1 / 8)
    assert _f(m["npix"]) == 8
    assert all(v.dtype == torch.float32 and v.dim() == 0 for v in m.values())
    assert not any(k.startswith(("nocc/", "edge/", "flat/")) for k in m)


def test_threshold_is_strict_and_keys():
    gt = torch.full((1, 4, 4), 5.0)  # [B, H, W] accepted
    pred = gt + 1.0  # error exactly 1: not > 1
    m = disparity_metrics(pred, gt, thresholds=(1, 0.25), edge_threshold=None)
    assert _f(m["bad1"]) == 0.0 and _f(m["bad0.25"]) == 100.0
    assert "bad0.5" not in m


def test_valid_and_nocc_masks():
    gt = torch.tensor([[[[4.0, 4.0, 4.0], [4.0, float("inf"), 0.0]]]])
    pred = torch.tensor([[[[4.0, 6.0, 4.0], [9.0, 1e9, -5.0]]]])
    valid = torch.tensor([[[[1.0, 1.0, 1.0], [0.0, 1.0, 1.0]]]])  # float mask; inf and 0 gt drop out anyway
    nocc = torch.tensor([[[[True, False, True], [True, True, True]]]])
    m = disparity_metrics(pred, gt, valid, nocc=nocc, edge_threshold=None)
    assert _f(m["npix"]) == 3
    assert _f(m["epe"]) == pytest.approx(2.0 / 3)
    assert _f(m["bad1"]) == pytest.approx(100 / 3)
    assert _f(m["nocc/npix"]) == 2 and _f(m["nocc/epe"]) == 0.0 and _f(m["nocc/bad1"]) == 0.0
    assert torch.isfinite(torch.stack(list(m.values()))).all()


def test_edge_and_flat_regions_by_hand():
    # vertical step 10 -> 20 between columns 2 and 3 of a 5 x 6 map.
    # Prewitt "sum": |Gx + Gy| = 30 at columns 2 and 3 (interior rows), 0 elsewhere,
    # zero border: edge pixels = rows 1..3 x cols 2..3 = 6. Pixels with a fully valid
    # 3x3 neighbourhood = rows 1..3 x cols 1..4 = 12 -> flat = 6.
    gt = torch.full((1, 1, 5, 6), 10.0)
    gt[..., 3:] = 20.0
    pred = gt.clone()
    pred[0, 0, 2, 2] += 2.5  # edge pixel
    pred[0, 0, 2, 1] += 0.75  # flat pixel
    pred[0, 0, 0, 0] += 5.0  # border: neither edge nor flat
    m = disparity_metrics(pred, gt)
    assert _f(m["edge/npix"]) == 6 and _f(m["flat/npix"]) == 6
    assert _f(m["edge/epe"]) == pytest.approx(2.5 / 6)
    assert _f(m["edge/bad2"]) == pytest.approx(100 / 6)
    assert _f(m["flat/epe"]) == pytest.approx(0.75 / 6)
    assert _f(m["flat/bad0.5"]) == pytest.approx(100 / 6) and _f(m["flat/bad1"]) == 0.0
    assert _f(m["epe"]) == pytest.approx((2.5 + 0.75 + 5.0) / 30)
    # a higher threshold removes the edge (Prewitt response is 30)
    m2 = disparity_metrics(pred, gt, edge_threshold=31.0)
    assert _f(m2["edge/npix"]) == 0 and _f(m2["edge/epe"]) == 0.0 and _f(m2["flat/npix"]) == 12


def test_edge_region_matches_dape_edge_target():
    dape = pytest.importorskip("stepreg.dape")
    g = torch.Generator().manual_seed(0)
    gt = (torch.rand(2, 1, 12, 16, generator=g) * 4).round() * 5 + 1  # blocky, many steps
    pred = gt + torch.randn(gt.shape, generator=g)
    m = disparity_metrics(pred, gt, per_image=True)
    edge = dape.edge_target(gt, threshold=5.0) > 0.5
    inner = torch.zeros_like(edge)
    inner[..., 1:-1, 1:-1] = True
    torch.testing.assert_close(m["edge/npix"], (edge & inner).float().sum(dim=(1, 2, 3)))
    torch.testing.assert_close(m["flat/npix"], (~edge & inner).float().sum(dim=(1, 2, 3)))


def test_sparse_gt_holes_are_not_edges():
    gt = torch.full((1, 1, 7, 7), 30.0)
    valid = torch.ones_like(gt, dtype=torch.bool)
    valid[0, 0, 3, 3] = False  # a hole: its neighbours see a jump, but are not classified
    gt[0, 0, 3, 3] = 0.0
    m = disparity_metrics(gt, gt, valid)
    assert _f(m["edge/npix"]) == 0
    assert _f(m["flat/npix"]) == 25 - 9  # interior 5x5 minus the hole's 3x3 neighbourhood


def test_per_image_and_empty_images():
    gt = torch.full((3, 1, 2, 2), 8.0)
    pred = gt.clone()
    pred[0] += 2.0  # image 0: all bad at 1 px
    pred[1, 0, 0, 0] += 2.0  # image 1: one of four
    valid = torch.ones_like(gt, dtype=torch.bool)
    valid[2] = False  # image 2: no ground truth
    pi = disparity_metrics(pred, gt, valid, per_image=True, edge_threshold=None)
    assert pi["epe"].shape == (3,)
    torch.testing.assert_close(pi["epe"], torch.tensor([2.0, 0.5, 0.0]))
    torch.testing.assert_close(pi["bad1"], torch.tensor([100.0, 25.0, 0.0]))
    torch.testing.assert_close(pi["npix"], torch.tensor([4.0, 4.0, 0.0]))
    batch = disparity_metrics(pred, gt, valid, edge_threshold=None)
    assert _f(batch["epe"]) == pytest.approx(10.0 / 8)
    none = disparity_metrics(pred, gt, torch.zeros_like(valid))
    assert all(_f(v) == 0.0 for v in none.values())


def test_accumulator_pixel_vs_image_weighting():
    acc = MetricAccumulator(edge_threshold=None)
    # image A: 4 valid pixels, all with error 1.5; image B: 1 valid pixel, error 0
    gt = torch.full((1, 1, 2, 2), 10.0)
    acc.update(gt + 1.5, gt)
    valid_b = torch.zeros(1, 1, 2, 2, dtype=torch.bool)
    valid_b[0, 0, 0, 0] = True
    acc.update(gt, gt, valid_b, nocc=valid_b)
    acc.update(gt, gt, torch.zeros_like(valid_b))  # empty image: contributes nothing
    out = acc.compute()
    assert out["px/epe"] == pytest.approx(6.0 / 5)
    assert out["img/epe"] == pytest.approx((1.5 + 0.0) / 2)
    assert out["px/bad1"] == pytest.approx(80.0)
    assert out["img/bad1"] == pytest.approx(50.0)
    assert out["npix"] == 5 and out["num_images"] == 2
    # the nocc region was only given for image B (first update had no nocc)
    assert out["nocc/num_images"] == 1 and out["img/nocc/epe"] == 0.0
    acc.reset()
    assert acc.compute() == {}


def test_accumulator_matches_batch_call():
    g = torch.Generator().manual_seed(1)
    gt = torch.rand(4, 1, 10, 12, generator=g) * 50 + 1
    pred = gt + torch.randn(gt.shape, generator=g) * 3
    valid = torch.rand(gt.shape, generator=g) > 0.2
    acc = MetricAccumulator()
    for i in range(4):
        acc.update(pred[i : i + 1], gt[i : i + 1], valid[i : i + 1])
    out = acc.compute()
    whole = disparity_metrics(pred, gt, valid)
    per = disparity_metrics(pred, gt, valid, per_image=True)
    for k in ("epe", "bad1", "d1", "edge/epe", "flat/bad3"):
        assert out[f"px/{k}"] == pytest.approx(_f(whole[k]), rel=1e-5)
    assert out["img/bad2"] == pytest.approx(_f(per["bad2"].mean()), rel=1e-5)


def test_no_host_sync_runs_on_meta_device():
    # data-dependent operations (.item(), boolean indexing) are impossible on "meta"
    gt = torch.rand(2, 1, 8, 8, device="meta")
    pred = torch.rand(2, 1, 8, 8, device="meta")
    m = disparity_metrics(pred, gt, gt > 0.5, nocc=gt > 0.2, per_image=True)
    assert m["edge/epe"].shape == (2,) and m["nocc/d1"].device.type == "meta"


def test_shape_errors():
    with pytest.raises(ValueError):
        disparity_metrics(torch.zeros(1, 1, 4, 4), torch.zeros(1, 1, 4, 5))
    with pytest.raises(ValueError):
        disparity_metrics(torch.zeros(1, 2, 4, 4), torch.zeros(1, 2, 4, 4))


def test_nonfinite_predictions_are_bad_pixels_and_counted():
    from stepreg.metrics import MetricAccumulator, disparity_metrics

    gt = torch.full((2, 1, 6, 7), 10.0)
    valid = torch.ones_like(gt, dtype=torch.bool)
    valid[1, 0, 0, 0] = False
    nan = torch.full_like(gt, float("nan"))
    m = disparity_metrics(nan, gt, valid, edge_threshold=None)
    assert m["npix"].item() == 83 and m["nonfinite"].item() == 83
    for key in ("bad0.5", "bad1", "bad2", "bad3", "d1"):
        assert m[key].item() == 100.0, key
    assert m["epe"].item() == float("inf")

    pred = gt.clone()
    pred[0, 0, 2, 3] = float("inf")
    pred[1, 0, 0, 0] = float("nan")  # not a counted pixel (invalid): ignored
    m = disparity_metrics(pred, gt, valid, edge_threshold=None, per_image=True)
    assert m["nonfinite"].tolist() == [1.0, 0.0]
    assert m["epe"][0].item() == float("inf") and m["epe"][1].item() == 0.0
    assert m["bad3"][0].item() == pytest.approx(100.0 / 42) and m["bad3"][1].item() == 0.0

    acc = MetricAccumulator(edge_threshold=None)
    acc.update(pred, gt, valid)
    out = acc.compute()
    assert out["nonfinite"] == 1.0 and out["npix"] == 83.0
    assert out["px/epe"] == float("inf") and out["px/bad1"] == pytest.approx(100.0 / 83)
