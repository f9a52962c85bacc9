"""Tests of stepreg.data: file formats, readers on tiny fixtures laid out like the
real archives, the synthetic set, augmentation and padding."""

import struct
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

pytest.importorskip("PIL")

from stepreg.data import (  # noqa: E402
    ETH3D, KITTI, InputPadder, Middlebury, SceneFlow, StereoAugmentor, SyntheticStereo, read_edge_png, read_image,
    read_kitti_disp, read_pfm, write_image, write_kitti_disp, write_pfm,
)
from stepreg.data.augment import SparseStereoAugmentor  # noqa: E402

H, W = 6, 8


def _img(rng, gray=False):
    shape = (H, W) if gray else (H, W, 3)
    return rng.integers(0, 256, size=shape, dtype=np.uint8)


# --------------------------------------------------------------------------- PFM
@pytest.mark.parametrize("channels", [1, 3])
def test_pfm_round_trip(tmp_path, channels):
    rng = np.random.default_rng(0)
    a = rng.standard_normal((5, 7) if channels == 1 else (5, 7, 3)).astype(np.float32)
    a.flat[3] = np.inf
    p = tmp_path / "x.pfm"
    write_pfm(p, a)
    head = p.read_bytes()[:12]
    assert head == (b"Pf\n7 5\n-1.0\n" if channels == 1 else b"PF\n7 5\n-1.0\n")  # little-endian
    b = read_pfm(p)
    assert b.dtype == np.float32 and b.shape == a.shape
    np.testing.assert_array_equal(b, a)


def test_pfm_row_order_and_endianness_from_raw_bytes(tmp_path):
    # hand-written file: big-endian (positive scale), rows stored bottom-up
    rows_bottom_up = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    body = b"".join(struct.pack(">3f", *r) for r in rows_bottom_up)
    p = tmp_path / "be.pfm"
    p.write_bytes(b"Pf\n3 2\n1.0\n" + body)
    np.testing.assert_array_equal(read_pfm(p), [[4, 5, 6], [1, 2, 3]])
    # same values little-endian, header on one line separated by spaces
    body = b"".join(struct.pack("<3f", *r) for r in rows_bottom_up)
    p.write_bytes(b"Pf 3 2 -1\n" + body)
    np.testing.assert_array_equal(read_pfm(p), [[4, 5, 6], [1, 2, 3]])


def test_pfm_errors_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pfm"):
        read_pfm(tmp_path / "missing.pfm")
    bad = tmp_path / "bad.pfm"
    bad.write_bytes(b"P6\n3 2\n255\n" + bytes(18))
    with pytest.raises(ValueError, match="bad.pfm"):
        read_pfm(bad)
    short = tmp_path / "short.pfm"
    short.write_bytes(b"Pf\n3 2\n-1\n" + bytes(20))  # needs 24 bytes
    with pytest.raises(ValueError, match="short.pfm"):
        read_pfm(short)
    hdr = tmp_path / "hdr.pfm"
    hdr.write_bytes(b"Pf\nthree 2\n-1\n" + bytes(24))
    with pytest.raises(ValueError, match="hdr.pfm"):
        read_pfm(hdr)


def test_pfm_accepts_crlf_header_and_trailing_bytes_but_not_too_few(tmp_path):
    rows_bottom_up = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    body = b"".join(struct.pack("<3f", *r) for r in rows_bottom_up)
    expected = [[4, 5, 6], [1, 2, 3]]
    p = tmp_path / "x.pfm"
    p.write_bytes(b"Pf\r\n3 2\r\n-1.0\r\n" + body)  # header written on Windows
    np.testing.assert_array_equal(read_pfm(p), expected)
    for tail in (b"\n", b"\x00", bytes(7)):  # bytes after the data are ignored
        p.write_bytes(b"Pf\n3 2\n-1.0\n" + body + tail)
        np.testing.assert_array_equal(read_pfm(p), expected)
    p.write_bytes(b"Pf\r\n3 2\r\n-1.0\r\n" + body + b"\x01")
    np.testing.assert_array_equal(read_pfm(p), expected)
    p.write_bytes(b"Pf\r3 2\r-1.0\r" + body)  # "\r" alone still ends each field
    np.testing.assert_array_equal(read_pfm(p), expected)
    for short in (body[:-1], body[:4], b""):
        p.write_bytes(b"Pf\r\n3 2\r\n-1.0\r\n" + short)
        with pytest.raises(ValueError, match="truncated PFM file .*x.pfm"):
            read_pfm(p)


# --------------------------------------------------------------------------- PNG
def test_kitti_png_round_trip(tmp_path):
    d = np.array([[0.0, 1.5, 100.25], [np.inf, 3.0 + 1 / 256, 255.99]], dtype=np.float32)
    p = tmp_path / "000000_10.png"
    write_kitti_disp(p, d)
    raw = np.array(__import__("PIL.Image", fromlist=["Image"]).open(p))
    assert raw.dtype == np.uint16
    assert raw[0, 0] == 0 and raw[1, 0] == 0 and raw[0, 1] == 384
    disp, valid = read_kitti_disp(p)
    np.testing.assert_array_equal(valid, [[False, True, True], [False, True, True]])
    np.testing.assert_allclose(disp[valid], d[np.isfinite(d) & (d > 0)], atol=1 / 512)
    assert disp[0, 0] == 0


def test_kitti_png_rejects_8bit_and_corrupt(tmp_path):
    p8 = tmp_path / "eight.png"
    write_image(p8, np.zeros((2, 2), np.uint8))
    with pytest.raises(ValueError, match="eight.png"):
        read_kitti_disp(p8)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    with pytest.raises(ValueError, match="junk.png"):
        read_kitti_disp(junk)
    with pytest.raises(FileNotFoundError, match="nope.png"):
        read_kitti_disp(tmp_path / "nope.png")


def _png_bytes(width, height, bit_depth, colour_type, channels):
    """A valid PNG built with zlib + struct (Pillow cannot write 48-bit RGB)."""
    import zlib

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    row = bytes([0]) + bytes(range(width * channels * bit_depth // 8))  # filter 0, then the pixels
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(row * height))
            + chunk(b"IEND", b""))


def test_kitti_png_says_what_a_wrong_png_really_is(tmp_path):
    Image = pytest.importorskip("PIL.Image")
    rgb48 = tmp_path / "rgb48.png"
    rgb48.write_bytes(_png_bytes(4, 3, 16, 2, 3))
    assert Image.open(rgb48).size == (4, 3)  # a valid file Pillow opens (down-converted to 8 bit)
    with pytest.raises(ValueError, match=r"rgb48.png is a 16-bit-per-channel RGB PNG; KITTI disparity "
                                         r"maps are single-channel 16-bit"):
        read_kitti_disp(rgb48)
    gray8 = tmp_path / "gray8.png"
    write_image(gray8, np.zeros((2, 2), np.uint8))
    with pytest.raises(ValueError, match="gray8.png is an 8-bit grayscale PNG"):
        read_kitti_disp(gray8)
    rgba16 = tmp_path / "rgba16.png"
    rgba16.write_bytes(_png_bytes(2, 2, 16, 6, 4))
    with pytest.raises(ValueError, match="is a 16-bit-per-channel RGBA PNG"):
        read_kitti_disp(rgba16)
    gray16 = tmp_path / "gray16.png"
    gray16.write_bytes(_png_bytes(2, 1, 16, 0, 1))  # pixels 0x0001, 0x0203
    disp, valid = read_kitti_disp(gray16)
    np.testing.assert_array_equal(disp, [[1 / 256, 0x0203 / 256]])
    assert valid.all()


def test_read_image_modes(tmp_path):
    rng = np.random.default_rng(1)
    g = _img(rng, gray=True)
    write_image(tmp_path / "g.png", g)
    out = read_image(tmp_path / "g.png")
    assert out.shape == (H, W, 3) and out.dtype == np.uint8
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], g)
    from PIL import Image

    rgba = rng.integers(0, 256, size=(H, W, 4), dtype=np.uint8)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), rgba[..., :3])
    yy, xx = np.mgrid[0:16, 0:16]
    rgb = np.stack([yy * 12, xx * 12, 100 + yy + xx], -1).astype(np.uint8)  # smooth: JPEG keeps it
    Image.fromarray(rgb).save(tmp_path / "c.jpg", quality=95)
    assert np.abs(read_image(tmp_path / "c.jpg").astype(int) - rgb).mean() < 4
    (tmp_path / "bad.png").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="bad.png"):
        read_image(tmp_path / "bad.png")


def test_edge_png_scaling(tmp_path):
    e = np.array([[0, 255], [51, 128]], np.uint8)
    write_image(tmp_path / "e.png", e)
    np.testing.assert_allclose(read_edge_png(tmp_path / "e.png"), e / 255.0, rtol=1e-6)


# --------------------------------------------------------------------------- fixtures
def _write_pair(left, right, rng, gray=False):
    left.parent.mkdir(parents=True, exist_ok=True)
    right.parent.mkdir(parents=True, exist_ok=True)
    a, b = _img(rng, gray), _img(rng, gray)
    write_image(left, a)
    write_image(right, b)
    return a, b


def _disp(rng, lo=1.0, hi=30.0):
    return rng.uniform(lo, hi, size=(H, W)).astype(np.float32)


def make_sceneflow(root: Path, rng):
    """Two FlyingThings3D TRAIN frames, one TEST frame, one Monkaa, one Driving (clean + final)."""
    truth = {}
    frames = {
        "FlyingThings3D": ["TRAIN/A/0000/{side}/0006.png", "TRAIN/B/0001/{side}/0007.png", "TEST/A/0000/{side}/0006.png"],
        "Monkaa": ["a_rain_of_stones_x2/{side}/0000.png"],
        "Driving": ["15mm_focallength/scene_forwards/fast/{side}/0001.png"],
    }
    for subset, rels in frames.items():
        for rel in rels:
            d = _disp(rng)
            dp = root / subset / "disparity" / rel.format(side="left").replace(".png", ".pfm")
            dp.parent.mkdir(parents=True, exist_ok=True)
            write_pfm(dp, d)
            for pas in ("clean", "final"):
                base = root / subset / f"frames_{pas}pass"
                a, b = _write_pair(base / rel.format(side="left"), base / rel.format(side="right"), rng)
                truth[(pas, str((base / rel.format(side="left")).relative_to(root).with_suffix("")))] = (a, b, d)
    return truth


def test_sceneflow_reader(tmp_path):
    rng = np.random.default_rng(2)
    truth = make_sceneflow(tmp_path, rng)
    train = SceneFlow(tmp_path, split="train", pass_="clean")
    assert len(train) == 4  # 2 FlyingThings3D TRAIN + Monkaa + Driving
    test = SceneFlow(tmp_path, split="test", pass_="final")
    assert len(test) == 1 and "TEST" in test[0]["name"]
    for ds, pas in ((train, "clean"), (test, "final")):
        for i in range(len(ds)):
            s = ds[i]
            a, b, d = truth[(pas, s["name"])]
            assert s["left"].shape == (3, H, W) and s["left"].dtype == torch.float32
            np.testing.assert_array_equal(s["left"].permute(1, 2, 0).numpy(), a)
            np.testing.assert_array_equal(s["right"].permute(1, 2, 0).numpy(), b)
            np.testing.assert_array_equal(s["disp"][0].numpy(), d)
            assert s["valid"].dtype == torch.bool and bool(s["valid"].all())
            assert "nocc" not in s and "edge" not in s
    only_things = SceneFlow(tmp_path, subsets=("FlyingThings3D",))
    assert len(only_things) == 2


def test_sceneflow_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        SceneFlow(tmp_path / "nowhere")
    rng = np.random.default_rng(3)
    make_sceneflow(tmp_path, rng)
    pfm = tmp_path / "Monkaa/disparity/a_rain_of_stones_x2/left/0000.pfm"
    pfm.unlink()
    with pytest.raises(FileNotFoundError, match="0000.pfm"):
        SceneFlow(tmp_path)
    pfm.write_bytes(b"Pf\n8 6\n-1\n" + bytes(10))  # truncated
    ds = SceneFlow(tmp_path, subsets=("Monkaa",))
    with pytest.raises(ValueError, match="0000.pfm"):
        ds[0]
    empty = tmp_path / "empty"
    for s in ("FlyingThings3D/frames_cleanpass/TRAIN", "FlyingThings3D/disparity"):
        (empty / s).mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="no SceneFlow"):
        SceneFlow(empty, subsets=("FlyingThings3D",))


@pytest.mark.parametrize("year", [2012, 2015])
def test_kitti_reader(tmp_path, year):
    rng = np.random.default_rng(year)
    im_l, im_r, occ, noc = KITTI.LAYOUT[year]
    t = tmp_path / "training"
    truth = {}
    for i in range(2):
        name = f"{i:06d}_10.png"
        a, b = _write_pair(t / im_l / name, t / im_r / name, rng)
        _write_pair(t / im_l / f"{i:06d}_11.png", t / im_r / f"{i:06d}_11.png", rng)  # not a reference frame
        d = np.round(_disp(rng) * 256) / 256
        v = rng.random((H, W)) < 0.6
        n = v & (rng.random((H, W)) < 0.7)
        for folder, m in ((occ, v), (noc, n)):
            (t / folder).mkdir(exist_ok=True)
            write_kitti_disp(t / folder / name, d, m)
        truth[i] = (a, b, d, v, n)
    ds = KITTI(tmp_path, year=year)
    assert len(ds) == 2
    for i in range(2):
        s = ds[i]
        a, b, d, v, n = truth[i]
        np.testing.assert_array_equal(s["left"].permute(1, 2, 0).numpy(), a)
        np.testing.assert_array_equal(s["valid"][0].numpy(), v)
        np.testing.assert_array_equal(s["nocc"][0].numpy(), n)
        np.testing.assert_allclose(s["disp"][0].numpy(), np.where(v, d, 0), atol=1e-6)
        assert s["name"].endswith(f"{i:06d}_10")
    # without the disp_noc folder there is no nocc key
    for f in (t / noc).iterdir():
        f.unlink()
    (t / noc).rmdir()
    assert "nocc" not in KITTI(tmp_path, year=year)[0]
    (t / im_r / "000001_10.png").unlink()
    with pytest.raises(FileNotFoundError, match="000001_10.png"):
        KITTI(tmp_path, year=year)
    with pytest.raises(ValueError):
        KITTI(tmp_path, year=2013)


def _write_midd_scene(scene: Path, rng, gray=False):
    a, b = _write_pair(scene / "im0.png", scene / "im1.png", rng, gray=gray)
    d = _disp(rng)
    d[0, :3] = np.inf
    return a, b, d


def _mask_png(path: Path, rng, d):
    m = np.where(rng.random((H, W)) < 0.7, 255, 128).astype(np.uint8)
    m[~np.isfinite(d)] = 0
    path.parent.mkdir(parents=True, exist_ok=True)
    write_image(path, m)
    return m


@pytest.mark.parametrize("res", ["F", "Q"])
def test_middlebury_reader(tmp_path, res):
    rng = np.random.default_rng(7)
    root = tmp_path / "MiddEval3"
    truth = {}
    for scene in ("Adirondack", "Jadeplant"):
        sd = root / f"training{res}" / scene
        a, b, d = _write_midd_scene(sd, rng)
        write_pfm(sd / "disp0GT.pfm", d)
        m = _mask_png(sd / "mask0nocc.png", rng, d)
        truth[scene] = (a, b, d, m)
    for r in (root, tmp_path):  # MiddEval3 folder or its parent
        ds = Middlebury(r, resolution=res)
        assert len(ds) == 2
        s = ds[0]
        a, b, d, m = truth["Adirondack"]
        assert s["name"] == f"training{res}/Adirondack"
        np.testing.assert_array_equal(s["right"].permute(1, 2, 0).numpy(), b)
        np.testing.assert_array_equal(s["valid"][0].numpy(), np.isfinite(d))
        np.testing.assert_array_equal(s["nocc"][0].numpy(), m == 255)
        np.testing.assert_array_equal(s["disp"][0].numpy(), np.where(np.isfinite(d), d, 0))
    with pytest.raises(FileNotFoundError, match="trainingH"):
        Middlebury(tmp_path, resolution="H")
    (root / f"training{res}" / "Jadeplant" / "mask0nocc.png").unlink()
    with pytest.raises(FileNotFoundError, match="mask0nocc.png"):
        Middlebury(tmp_path, resolution=res)


def test_eth3d_reader_and_edges(tmp_path):
    rng = np.random.default_rng(8)
    edge_root = tmp_path / "edges"
    truth = {}
    for scene in ("delivery_area_1l", "playground_1l"):
        a, b, d = _write_midd_scene(tmp_path / "two_view_training" / scene, rng, gray=True)
        g = tmp_path / "two_view_training_gt" / scene
        g.mkdir(parents=True)
        write_pfm(g / "disp0GT.pfm", d)
        m = _mask_png(g / "mask0nocc.png", rng, d)
        e = rng.integers(0, 256, size=(H, W), dtype=np.uint8)
        (edge_root / "two_view_training" / scene).mkdir(parents=True)
        write_image(edge_root / "two_view_training" / scene / "im0.png", e)
        truth[scene] = (a, d, m, e)
    ds = ETH3D(tmp_path, edge_root=edge_root)
    assert len(ds) == 2
    s = ds[1]
    a, d, m, e = truth["playground_1l"]
    for c in range(3):  # grayscale replicated
        np.testing.assert_array_equal(s["left"][c].numpy(), a)
    np.testing.assert_array_equal(s["nocc"][0].numpy(), m == 255)
    np.testing.assert_allclose(s["edge"][0].numpy(), e / 255.0, rtol=1e-6)
    assert s["edge"].shape == (1, H, W)

    # DAPE sparsification around the reader (its edges): never keeps edge pixels, "fixed" is reproducible
    from stepreg.engine.data import TrainingSet
    fixed = TrainingSet(ds, sparsify="fixed", sparsify_t=0.5, sparsify_keep=0.5)
    f1, f2 = fixed[1]["valid"], fixed[(3, 1)]["valid"]
    assert torch.equal(f1, f2)
    assert not bool((f1 & (s["edge"] >= 0.5)).any())
    assert not bool((f1 & ~s["valid"]).any())
    assert bool((fixed[1]["disp"][~f1] == 0).all())
    fresh = TrainingSet(ds, sparsify="fresh", sparsify_t=2.0, sparsify_keep=0.5)
    draws = [fresh[(epoch, 1)]["valid"] for epoch in range(6)]
    assert any(not torch.equal(draws[0], x) for x in draws[1:])
    with pytest.raises(ValueError, match="edge_root"):
        TrainingSet(ETH3D(tmp_path), sparsify="fresh")[1]
    (edge_root / "two_view_training" / "delivery_area_1l" / "im0.png").unlink()
    with pytest.raises(FileNotFoundError, match="im0.png"):
        ETH3D(tmp_path, edge_root=edge_root)


def test_reader_in_a_training_set_with_augmentation_and_a_dataloader(tmp_path):
    rng = np.random.default_rng(9)
    make_sceneflow(tmp_path, rng)
    from stepreg.engine.data import TrainingSet
    aug = SparseStereoAugmentor((4, 6), min_scale=0.0, max_scale=0.0, seed=0)
    ds = TrainingSet(SceneFlow(tmp_path), augmentor=aug)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    assert batch["left"].shape == (2, 3, 4, 6) and batch["valid"].shape == (2, 1, 4, 6)


# --------------------------------------------------------------------------- synthetic
def _pixel_grid(h, w):
    return np.meshgrid(np.arange(h, dtype=np.float32), np.arange(w, dtype=np.float32), indexing="ij")


# The synthetic set itself is tested in tests/test_synthetic.py.


# --------------------------------------------------------------------------- augmentation
def _synthetic_clean(size=(48, 96)):
    return SyntheticStereo.source_domain(2, size=size, noise=0.0, blur=0.0, photometric=0.0, textureless_prob=0.0)[0]


def _warp_error(sample, region):
    h, w = sample["disp"].shape[-2:]
    ys, xs = _pixel_grid(h, w)
    xr = torch.from_numpy(xs) - sample["disp"][0]
    grid = torch.stack([2 * xr / (w - 1) - 1, torch.from_numpy(2 * ys / (h - 1) - 1)], -1)
    warped = F.grid_sample(sample["right"][None], grid[None], align_corners=True)[0]
    err = (warped - sample["left"]).abs().mean(0)
    return err[region]


def test_dense_augmentor_keeps_views_consistent():
    s = _synthetic_clean()
    nocc = s["nocc"][0]
    core = nocc.clone()
    for dx in (-2, -1, 1, 2):  # erode along x: stay away from discontinuities
        core &= torch.roll(nocc, dx, dims=1)
    base = _warp_error(s, core).median()
    aug = StereoAugmentor((32, 64), min_scale=-0.3, max_scale=0.6, photometric=False, seed=0)
    for k in range(4):
        p = aug.sample_params(s["left"].shape[-2:], np.random.default_rng(k))
        out = aug.apply(s, p)
        assert out["left"].shape == (3, 32, 64) and out["disp"].shape == (1, 32, 64)
        n = out["nocc"][0]
        c = n.clone()
        for dx in (-3, -2, -1, 1, 2, 3):
            c &= torch.roll(n, dx, dims=1)
        c[:, :3] = False
        c[:, -3:] = False
        assert c.float().mean() > 0.2
        err = _warp_error(out, c)
        assert err.median() < base + 1.5, (k, float(err.median()), float(base))
        assert not bool((out["nocc"] & ~out["valid"]).any())


def test_dense_augmentor_scales_disparity_and_never_invents_valid():
    rng = np.random.default_rng(0)
    h, w = 40, 60
    valid = torch.from_numpy(rng.random((1, h, w)) > 0.3)
    sample = {
        "left": torch.rand(3, h, w) * 255,
        "right": torch.rand(3, h, w) * 255,
        "disp": torch.where(valid, torch.tensor(10.0), torch.tensor(1e6)),  # huge junk off the mask
        "valid": valid,
    }
    aug = StereoAugmentor((24, 40), min_scale=0.2, max_scale=0.6, photometric=False, seed=1)
    for k in range(3):
        p = aug.sample_params((h, w), np.random.default_rng(k))
        out = aug.apply(sample, p)
        fx = p.out_size[1] / w
        v = out["valid"]
        assert bool(v.any())
        torch.testing.assert_close(out["disp"][v], torch.full_like(out["disp"][v], 10.0 * fx))
        assert bool((out["disp"][~v] == 0).all())
        # a resize of the valid mask itself bounds the result
        ref = F.interpolate(valid[None].float(), size=p.out_size, mode="bilinear", align_corners=False)[0]
        ref = ref[..., p.crop_y : p.crop_y + 24, p.crop_x : p.crop_x + 40]
        assert not bool((v & (ref < 0.999)).any())


def test_sparse_augmentor_moves_samples():
    rng = np.random.default_rng(1)
    h, w = 30, 50
    valid = torch.from_numpy(rng.random((1, h, w)) < 0.3)
    ids = torch.arange(h * w, dtype=torch.float32).view(1, h, w)
    disp = torch.where(valid, 5.0 + ids / 100.0, torch.zeros(()))  # unique value per pixel
    sample = {"left": torch.rand(3, h, w) * 255, "right": torch.rand(3, h, w) * 255, "disp": disp, "valid": valid,
              "nocc": valid & torch.from_numpy(rng.random((1, h, w)) < 0.5)}
    aug = SparseStereoAugmentor((20, 30), min_scale=-0.2, max_scale=0.8, spatial_prob=1.0, photometric=False, seed=0)
    for k in range(4):
        p = aug.sample_params((h, w), np.random.default_rng(k))
        out = aug.apply(sample, p)
        fx = p.out_size[1] / w
        fy = p.out_size[0] / h
        v = out["valid"][0]
        assert bool(v.any()) and int(v.sum()) <= int(valid.sum())
        assert bool((out["disp"][0][~v] == 0).all())
        yy, xx = torch.nonzero(v, as_tuple=True)
        src = torch.round((out["disp"][0][yy, xx] / fx - 5.0) * 100.0).long()  # recover the source pixel
        sy, sx = src // w, src % w
        assert bool(valid[0, sy, sx].all())  # came from a valid pixel
        ty = torch.round((sy.float() + 0.5) * fy - 0.5).long() - p.crop_y
        tx = torch.round((sx.float() + 0.5) * fx - 0.5).long() - p.crop_x
        assert torch.equal(ty, yy) and torch.equal(tx, xx)  # ... and landed where it maps to
        assert torch.equal(out["nocc"][0][yy, xx], sample["nocc"][0, sy, sx])


def test_augmentor_photometric_and_seeding():
    img = torch.rand(3, 40, 60) * 255
    sample = {"left": img, "right": img.clone(), "disp": torch.full((1, 40, 60), 4.0),
              "valid": torch.ones(1, 40, 60, dtype=torch.bool)}
    aug = StereoAugmentor((32, 48), asymmetric_prob=0.0, eraser_prob=0.0, seed=3)
    out = aug(sample)
    same = aug.apply(sample, aug.sample_params((40, 60), np.random.default_rng(5)))
    again = aug.apply(sample, aug.sample_params((40, 60), np.random.default_rng(5)))
    assert torch.equal(same["left"], again["left"])
    assert float(out["left"].min()) >= 0 and float(out["left"].max()) <= 255
    # symmetric jitter and no y-jitter: identical inputs stay identical
    assert torch.equal(out["left"], out["right"])
    asym = StereoAugmentor((32, 48), asymmetric_prob=1.0, eraser_prob=1.0, seed=3)(sample)
    assert not torch.equal(asym["left"], asym["right"])
    a1 = StereoAugmentor((32, 48), seed=11)(sample)
    a2 = StereoAugmentor((32, 48), seed=11)(sample)
    assert torch.equal(a1["left"], a2["left"]) and torch.equal(a1["disp"], a2["disp"])
    with pytest.raises(ValueError, match="right-view disparity"):
        StereoAugmentor((8, 8), do_flip="h")


def test_augmentor_vflip_and_yjitter():
    s = _synthetic_clean((40, 80))
    aug = StereoAugmentor((24, 48), min_scale=0.0, max_scale=0.0, stretch_prob=0.0, do_flip="v",
                          v_flip_prob=1.0, yjitter=True, photometric=False, seed=0)
    p = aug.sample_params((40, 80), np.random.default_rng(0))
    assert p.vflip and p.out_size is None and abs(p.crop_y_right - p.crop_y) <= 2
    out = aug.apply(s, p)
    y0, x0 = p.crop_y, p.crop_x
    flipped = s["disp"].flip(-2)[..., y0 : y0 + 24, x0 : x0 + 48]
    assert torch.equal(out["disp"], flipped)
    y1 = p.crop_y_right
    assert torch.equal(out["right"], s["right"].flip(-2)[..., y1 : y1 + 24, x0 : x0 + 48])


# --------------------------------------------------------------------------- padding
@pytest.mark.parametrize("mode", ["sintel", "kitti"])
@pytest.mark.parametrize("shape", [(2, 3, 37, 50), (1, 1, 32, 64)])
def test_input_padder_round_trip(mode, shape):
    x = torch.randn(*shape)
    padder = InputPadder(x.shape, divis_by=32, mode=mode)
    (y, m) = padder.pad(x, (x > 0))
    assert y.shape[-2] % 32 == 0 and y.shape[-1] % 32 == 0
    assert m.dtype == torch.bool and m.shape == y.shape
    assert torch.equal(padder.unpad(y), x)
    left, right, top, bottom = padder.padding
    if mode == "kitti":
        assert top == 0
    if left:
        assert torch.equal(y[..., top : top + shape[2], 0], x[..., 0])  # replicate padding
    if shape[-1] == 64:
        assert padder.padding == (0, 0, 0, 0) and torch.equal(y, x)
    d = torch.randn(shape[0], 1, y.shape[-2], y.shape[-1])
    assert padder.unpad(d).shape[-2:] == shape[-2:]


def test_input_padder_sintel_split():
    p = InputPadder((5, 13), divis_by=8)
    assert p.padding == (1, 2, 1, 2)
    assert InputPadder((5, 13), divis_by=8, mode="kitti").padding == (1, 2, 0, 3)


# --------------------------------------------------------------------------- scikit-image pair
def test_motorcycle():
    pytest.importorskip("skimage")
    from stepreg.data import motorcycle

    s = motorcycle()
    assert s["left"].shape == (3, 500, 741) and s["disp"].shape == (1, 500, 741)
    v = s["valid"][0]
    assert 0.8 < float(v.float().mean()) < 0.99
    d = s["disp"][0]
    assert float(d[v].min()) > 0 and bool((d[~v] == 0).all())
    # left(x) ~ right(x - d): much better than with the images swapped
    gl, gr = s["left"].mean(0), s["right"].mean(0)
    xs = torch.arange(741).float().expand(500, 741)
    xr = torch.round(xs - d).long().clamp(0, 740)
    good = (gl - gr.gather(1, xr)).abs()[v].median()
    swapped = (gr - gl.gather(1, xr)).abs()[v].median()
    assert good < 8 and swapped > 2 * good


def test_input_padder_takes_upstreams_positional_order():
    # upstream RAFT-Stereo / IGEV-Stereo: InputPadder(dims, mode='sintel', divis_by=8)
    x = torch.zeros(1, 3, 5, 13)
    assert InputPadder(x.shape, "kitti").padding == (1, 2, 0, 3)
    assert InputPadder(x.shape, "sintel", 8).padding == (1, 2, 1, 2)
    assert InputPadder(x.shape, "kitti", 32).padding == (9, 10, 0, 27)
    assert InputPadder(dims=x.shape, divis_by=16).padding == (1, 2, 5, 6)


def test_input_padder_rejects_bad_arguments_clearly():
    x = torch.zeros(1, 3, 5, 13)
    with pytest.raises(TypeError, match="divis_by=32 by keyword"):
        InputPadder(x.shape, 32)  # the old (shape, divis_by) positional order
    with pytest.raises(TypeError, match=r"pass x\.shape"):
        InputPadder(x)
    with pytest.raises(ValueError, match="'sintel' or 'kitti'"):
        InputPadder(x.shape, "center")
    with pytest.raises(TypeError, match="divis_by must be an integer"):
        InputPadder(x.shape, divis_by=8.0)
    with pytest.raises(ValueError, match="divis_by must be >= 1"):
        InputPadder(x.shape, divis_by=0)
    with pytest.raises(ValueError, match="at least two entries"):
        InputPadder((5,))
    with pytest.raises(TypeError, match="must be integers"):
        InputPadder((5.0, 13.0))
