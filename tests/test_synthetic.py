"""The procedural stereo set (stepreg.data.synthetic) and its textures (stepreg.data.textures)."""
from __future__ import annotations

import sys
import time

import numpy as np
import pytest
import torch
import torch.nn.functional as F

pytest.importorskip("skimage")  # the photo textures (the ``data`` extra)

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from stepreg.data import SyntheticStereo  # noqa: E402
from stepreg.data.synthetic import SOURCE_DOMAIN, TARGET_DOMAIN, VALIDATION_DOMAIN  # noqa: E402
from stepreg.data import textures  # noqa: E402

DOMAINS = ("source_domain", "validation_domain", "target_domain")
CLEAN = dict(noise=0.0, blur=0.0, photometric=0.0)


def _grid(h, w):
    return np.meshgrid(np.arange(h, dtype=np.float32), np.arange(w, dtype=np.float32), indexing="ij")


def _check_exact(ds: SyntheticStereo, index: int) -> None:
    """left(x) == right(x - d(x)) on nocc (continuous right view), nocc semantics."""
    s, scene = ds[index], ds.scene(index)
    h, w = ds.size
    ys, xs = _grid(h, w)
    d = s["disp"][0].numpy()
    nocc = s["nocc"][0].numpy()
    left = s["left"].permute(1, 2, 0).numpy()
    exact = scene.sample_right(xs - d, ys)
    if nocc.any():
        assert np.abs(exact - left).max(axis=-1)[nocc].max() < 1e-2
    # visible in both: in the right window, and the right camera sees the same surface there
    sid, _, _ = scene.composite(xs, ys, "left")
    sid_r, _, _ = scene.composite(xs - d, ys, "right")
    np.testing.assert_array_equal(nocc, (sid_r == sid) & (xs - d >= 0) & (xs - d <= w - 1))
    assert bool(s["valid"].all()) and float(s["disp"].min()) > 0


# --------------------------------------------------------------------------- items
def test_deterministic_and_well_formed():
    ds = SyntheticStereo.source_domain(num_samples=4)
    a, b = ds[2], SyntheticStereo.source_domain(num_samples=4)[2]
    for k in ("left", "right", "disp", "valid", "nocc"):
        assert torch.equal(a[k], b[k]), k
    assert a["name"] == "synthetic/000002"
    assert not torch.equal(ds[1]["left"], a["left"])
    assert not torch.equal(SyntheticStereo.source_domain(num_samples=4, seed=5)[2]["left"], a["left"])
    assert torch.equal(ds[-2]["disp"], a["disp"])
    with pytest.raises(IndexError):
        ds[4]
    h, w = ds.size
    assert a["left"].shape == (3, h, w) and a["right"].shape == (3, h, w) and a["disp"].shape == (1, h, w)
    assert a["left"].dtype == torch.float32 and a["nocc"].dtype == torch.bool and a["valid"].dtype == torch.bool
    assert float(a["left"].min()) >= 0 and float(a["left"].max()) <= 255
    xs = torch.arange(w).view(1, 1, w)
    assert not bool((a["nocc"] & (xs - a["disp"] < 0)).any())  # the left strip that leaves the right window


@pytest.mark.parametrize("domain", DOMAINS)
def test_left_equals_right_at_x_minus_d(domain):
    ds = getattr(SyntheticStereo, domain)(num_samples=3, textureless_prob=0.0, **CLEAN)
    h, w = ds.size
    ys, xs = _grid(h, w)
    for i in range(3):
        _check_exact(ds, i)
        s, scene = ds[i], ds.scene(i)
        d, nocc = s["disp"][0].numpy(), s["nocc"][0].numpy()
        left = s["left"].permute(1, 2, 0).numpy()
        # practical: bilinear sampling of the rendered right image at x - d(x), on
        # pixels whose two right-image neighbours show the same surface
        sid, _, _ = scene.composite(xs, ys, "left")
        f0 = np.floor(xs - d)
        s0, _, _ = scene.composite(f0, ys, "right")
        s1, _, _ = scene.composite(f0 + 1, ys, "right")
        m = nocc & (s0 == sid) & (s1 == sid) & (f0 >= 0) & (f0 + 1 <= w - 1)
        assert m.mean() > 0.3
        grid = torch.stack([torch.from_numpy(2 * (xs - d) / (w - 1) - 1), torch.from_numpy(2 * ys / (h - 1) - 1)], -1)
        warped = F.grid_sample(s["right"][None], grid[None], align_corners=True)[0].permute(1, 2, 0).numpy()
        err = np.abs(warped - left).mean(axis=-1)
        assert np.median(err[m]) < 1.5 and np.percentile(err[m], 90) < 12.0
        # occluded pixels really differ on average (the masks mean something)
        assert err[~nocc].mean() > 3 * err[m].mean()


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), h=st.integers(8, 40), w=st.integers(8, 72),
       scale=st.floats(1.0, 4.0), domain=st.sampled_from(DOMAINS), slant=st.floats(0.0, 4.0))
def test_exactness_property(seed, h, w, scale, domain, slant):
    ds = getattr(SyntheticStereo, domain)(num_samples=1, size=(h, w), seed=seed, scene_width=scale * w,
                                         slant=slant, **CLEAN)
    _check_exact(ds, 0)


def test_photometric_stage_changes_views_not_ground_truth():
    clean = SyntheticStereo.source_domain(2, **CLEAN)[1]
    for kw in (dict(photometric=0.3, asymmetric_prob=1.0, noise=0.0, blur=0.0), dict(noise=4.0, blur=0.0,
               photometric=0.0), dict(blur=1.5, noise=0.0, photometric=0.0)):
        s = SyntheticStereo.source_domain(2, **kw)[1]
        assert torch.equal(s["disp"], clean["disp"]) and torch.equal(s["nocc"], clean["nocc"])
        assert not torch.equal(s["left"], clean["left"]), kw
    # asymmetric: the right view's change is not the left view's
    s = SyntheticStereo.source_domain(2, photometric=0.3, asymmetric_prob=1.0, noise=0.0, blur=0.0)[1]
    ratio_l = (s["left"].mean() / clean["left"].mean()).item()
    ratio_r = (s["right"].mean() / clean["right"].mean()).item()
    assert abs(ratio_l - ratio_r) > 1e-3


# --------------------------------------------------------------------------- statistics
def _disparities(ds, n):
    return torch.cat([ds[i]["disp"].flatten() for i in range(n)]).numpy() / ds.scene_width


def test_disparity_statistics_like_sceneflow():
    ds = SyntheticStereo.source_domain(24)
    f = _disparities(ds, 24)
    lo = 0.5 * SOURCE_DOMAIN["background_frac"][0]  # the background plane keeps >= half its disparity
    assert f.min() >= lo * 0.99 and f.max() <= 2.0 * SOURCE_DOMAIN["disp_frac"][1]
    assert 0.015 < np.median(f) < 0.08  # median a few % of the scene width
    assert (f > 0.2).mean() < 0.1 and (f > 0.12).mean() > 0.03  # mostly under 20 %, a tail
    nocc = torch.cat([ds[i]["nocc"].flatten() for i in range(24)]).float().mean()
    assert 0.6 < float(nocc) < 0.95


def test_scene_width_scales_pixel_quantities():
    small = SyntheticStereo.source_domain(1)
    big = SyntheticStereo.source_domain(1, size=(128, 256))
    assert small.scene_width == 2 * 128 and big.scene_width == 2 * 256
    f_small, f_big = _disparities(small, 1), _disparities(big, 1)
    assert f_small.max() < 0.5 and f_big.max() < 0.5
    wide = SyntheticStereo.source_domain(1, scene_width=512)  # a 64x128 window of a 512-wide scene
    assert wide.size == (64, 128) and wide[0]["disp"].shape == (1, 64, 128)
    with pytest.raises(ValueError, match="scene_width"):
        SyntheticStereo(1, size=(64, 128), scene_width=100)


def test_domains_differ():
    assert VALIDATION_DOMAIN["photos"] != SOURCE_DOMAIN["photos"] != TARGET_DOMAIN["photos"]
    assert {k: v for k, v in VALIDATION_DOMAIN.items() if k != "photos"} == \
        {k: v for k, v in SOURCE_DOMAIN.items() if k != "photos"}
    assert TARGET_DOMAIN["photometric"] > SOURCE_DOMAIN["photometric"]
    assert TARGET_DOMAIN["shape_mix"] != SOURCE_DOMAIN["shape_mix"]
    a = SyntheticStereo.source_domain(1, seed=3)[0]["left"]
    b = SyntheticStereo.validation_domain(1, seed=3)[0]["left"]
    assert not torch.equal(a, b)


def test_shape_kinds_and_flat_textures_render():
    for kind in ("ellipse", "polygon", "blob", "silhouette"):
        ds = SyntheticStereo.source_domain(2, shape_mix={kind: 1.0}, num_shapes=(6, 6), **CLEAN)
        _check_exact(ds, 1)
    flat = SyntheticStereo.source_domain(1, textureless_prob=1.0, procedural_prob=0.0, **CLEAN)[0]
    assert float(flat["left"].std()) > 1  # several colours, shading ramps
    proc = SyntheticStereo.source_domain(1, textureless_prob=0.0, procedural_prob=1.0, **CLEAN)
    _check_exact(proc, 0)


def test_bad_arguments():
    for kw in (dict(photos="motorcycle"), dict(disp_frac=(0.3, 0.1)), dict(shape_mix={"chair": 1.0}),
               dict(procedural_prob=0.7, textureless_prob=0.5), dict(size=(4, 64)), dict(noise=(-1, 2))):
        with pytest.raises(ValueError):
            SyntheticStereo(1, **kw)


def test_speed():
    ds = SyntheticStereo.source_domain(num_samples=8)
    ds[0]
    t = time.process_time()
    for i in range(8):
        ds[i]
    per_item = (time.process_time() - t) / 8
    assert per_item < 0.1, per_item  # ~14 ms of CPU time here at 64x128; generous bound


# --------------------------------------------------------------------------- textures
def test_photo_sets_are_disjoint_and_exclude_the_test_pair():
    names = [n for v in textures.PHOTO_SETS.values() for n in v]
    assert len(names) == len(set(names))
    assert "stereo_motorcycle" not in names and "cat" not in names
    for which in textures.PHOTO_SETS:
        for p in textures.load_photos(which):
            assert p.levels[0].dtype == np.float32 and p.levels[0].shape[2] == 3
            assert 0 <= p.levels[0].min() and p.levels[0].max() <= 255
            for a, b in zip(p.levels, p.levels[1:]):
                assert b.shape[0] == a.shape[0] // 2 and b.shape[1] == a.shape[1] // 2


@settings(max_examples=30, deadline=None)
@given(h=st.integers(2, 9), w=st.integers(2, 9), seed=st.integers(0, 1000))
def test_sample_bilinear_matches_grid_sample_and_mirrors(h, w, seed):
    g = np.random.default_rng(seed)
    img = g.random((h, w, 2)).astype(np.float32)
    u = g.uniform(0, w - 1, 50).astype(np.float32)
    v = g.uniform(0, h - 1, 50).astype(np.float32)
    got = textures.sample_bilinear(img, u, v)
    grid = torch.from_numpy(np.stack([2 * u / (w - 1) - 1, 2 * v / (h - 1) - 1], -1)).view(1, 1, -1, 2)
    ref = F.grid_sample(torch.from_numpy(img).permute(2, 0, 1)[None], grid, align_corners=True)[0, :, 0].T.numpy()
    np.testing.assert_allclose(got, ref, atol=1e-5)
    # mirrored wrap-around: reflecting a coordinate about 0 or a period away changes nothing
    np.testing.assert_allclose(textures.sample_bilinear(img, -u, v), got, atol=1e-4)
    np.testing.assert_allclose(textures.sample_bilinear(img, u + 2 * (w - 1), v - 2 * (h - 1)), got, atol=1e-4)


def test_missing_scikit_image_names_the_extra(monkeypatch):
    textures._photo.cache_clear()
    monkeypatch.setitem(sys.modules, "skimage", None)
    try:
        with pytest.raises(ImportError, match=r"stepreg\[data\]"):
            textures.load_photos("train")
    finally:
        textures._photo.cache_clear()
