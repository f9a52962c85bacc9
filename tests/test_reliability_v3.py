"""The third set of adversarial families (issue 29): image dtypes and scales, paths by
another name, temporaries of other programs, complex tensors, the flow convention,
autocast, saved values (type, arity, range), unreadable data mid-run, tiny inputs and
empty batches. Each test covers a family (every reader, program or loss), not one case.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import stepreg
import stepreg.adapters
from stepreg import StepwiseConfig, dape, engine, metrics, targets, weights
from stepreg.adapters import wrap
from stepreg.adapters.igev_stereo import IGEVStereo, IGEVStereoConfig
from stepreg.adapters.raft_stereo import RAFTStereo, RAFTStereoConfig
from stepreg.adapters.raft_stereo.spec import RAFT_STEREO
from stepreg.data import read_image, write_image, write_kitti_disp, write_pfm
from stepreg.data.io import file_identity

from test_programs import call
from test_reliability import one_error_line, tiny_checkpoint

PIL = pytest.importorskip("PIL.Image")
torch.set_num_threads(1)


# --------------------------------------------------------------------------- 1. image dtypes
def _photo(seed=0, size=(12, 17)):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (*size, 3), dtype=np.uint8)


def _gray(rgb):
    return rgb[..., 0]


def _png16(path: Path, values: np.ndarray) -> Path:
    """A 16-bit PNG (gray [H, W] or RGB [H, W, 3]) written by hand: Pillow writes no 16-bit RGB."""
    import struct
    import zlib

    rows = values.astype(">u2")
    h, w = rows.shape[:2]
    raw = b"".join(b"\x00" + rows[i].tobytes() for i in range(h))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    colour = 2 if values.ndim == 3 else 0
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, colour, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))
    return path


def _variants(folder: Path):
    """(file, what read_image must give) for every dtype and mode it accepts."""
    rgb = _photo()
    g = _gray(rgb)
    g3 = np.repeat(g[..., None], 3, axis=2)
    out = []

    def save(name, array, mode=None, **kw):
        path = folder / name
        (PIL.fromarray(array, mode) if mode else PIL.fromarray(array)).save(path, **kw)
        return path

    out.append((save("rgb.png", rgb), rgb))
    out.append((save("gray.png", g), g3))
    out.append((save("rgba.png", np.dstack([rgb, np.full(g.shape, 77, np.uint8)])), rgb))
    out.append((save("gray_alpha.png", np.dstack([g, np.full(g.shape, 9, np.uint8)])), g3))
    pal = PIL.fromarray(rgb).quantize(16)
    pal.save(folder / "palette.png")
    out.append((folder / "palette.png", np.asarray(pal.convert("RGB"))))
    out.append((save("gray16.png", g.astype(np.uint16) * 257), g3))
    out.append((save("gray16.tif", g.astype(np.uint16) * 257), g3))
    out.append((save("float01.tif", g.astype(np.float32) / 255.0), g3))
    out.append((save("float255.tif", g.astype(np.float32)), g3))
    out.append((save("int32.tif", g.astype(np.int32)), g3))
    out.append((save("rgb.tif", rgb), rgb))
    wide = np.random.default_rng(1).integers(0, 65536, rgb.shape)  # 16-bit values that are no 8-bit image
    out.append((_png16(folder / "rgb16.png", wide), (wide >> 8).astype(np.uint8)))
    out.append((_png16(folder / "gray16_wide.png", wide[..., 0]),
                np.repeat((wide[..., :1] >> 8).astype(np.uint8), 3, axis=2)))
    out.append((_png16(folder / "rgb16_of_8bit.png", rgb.astype(np.uint16) * 257), rgb))
    write_pfm(folder / "rgb01.pfm", rgb.astype(np.float32) / 255.0)
    out.append((folder / "rgb01.pfm", rgb))
    write_pfm(folder / "gray255.pfm", g.astype(np.float32))
    out.append((folder / "gray255.pfm", g3))
    return out


def test_read_image_puts_every_dtype_and_mode_on_one_scale(tmp_path):
    for path, expected in _variants(tmp_path):
        got = read_image(path)
        assert got.dtype == np.uint8 and got.shape == expected.shape, path.name
        np.testing.assert_array_equal(got, expected, err_msg=path.name)


@pytest.mark.parametrize("name, array, words", [
    ("over.tif", np.full((4, 5), 300.0, np.float32), "float"),
    ("negative.tif", np.full((4, 5), -2.0, np.float32), "float"),
    ("nan.tif", np.full((4, 5), np.nan, np.float32), "non-finite"),
    ("wide.tif", np.full((4, 5), 1000, np.int32), "32-bit integer"),
])
def test_read_image_refuses_values_of_no_known_scale_naming_file_and_dtype(tmp_path, name, array, words):
    PIL.fromarray(array).save(tmp_path / name)
    with pytest.raises(ValueError, match=words) as err:
        read_image(tmp_path / name)
    assert name in str(err.value)


@pytest.mark.parametrize("suffix", ["png", "tif"])
def test_read_image_refuses_8bit_values_in_a_16bit_gray_file(tmp_path, suffix):
    """0-253 stored in 16 bits: read by the high byte it would be black; refused, naming the file."""
    values = np.arange(20, dtype=np.uint16).reshape(4, 5) * 13
    path = tmp_path / f"gray16_8bit.{suffix}"
    if suffix == "png":
        _png16(path, values)
    else:
        PIL.fromarray(values).save(path)
    with pytest.raises(ValueError, match="16-bit .* all fit 8 bits") as err:
        read_image(path)
    assert path.name in str(err.value)
    PIL.fromarray(np.zeros((4, 5), np.uint16)).save(tmp_path / "black16.tif")  # all zero: black either way
    assert int(read_image(tmp_path / "black16.tif").max()) == 0


def _pair_as(folder: Path, left: np.ndarray, right: np.ndarray, kind: str):
    """The pair saved as 8-bit PNG ('png') or float32 TIFF in [0, 1] ('float')."""
    (folder / "L").mkdir(parents=True, exist_ok=True)
    (folder / "R").mkdir(parents=True, exist_ok=True)
    paths = []
    for side, img in (("L", left), ("R", right)):
        if kind == "png":
            path = folder / side / "scene.png"
            write_image(path, img)
        else:  # three float planes are not a Pillow mode: a float PFM in [0, 1] and a gray float TIFF
            path = folder / side / "scene.pfm"
            write_pfm(path, img.astype(np.float32) / 255.0)
        paths.append(path)
    return paths


def test_predict_and_pseudo_labels_see_a_float_pair_as_its_8bit_twin(tmp_path, capsys):
    from stepreg.cli import pseudo_labels as cli
    from stepreg.dape import EdgeEstimator

    s = stepreg.data.SyntheticStereo.target_domain(1, size=(32, 64), seed=0)[0]
    left, right = (s[k].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy() for k in ("left", "right"))
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    torch.save(EdgeEstimator().state_dict(), tmp_path / "est.pt")
    results = {}
    for kind in ("png", "float"):
        folder = tmp_path / kind
        lp, rp = _pair_as(folder, left, right, kind)
        out = tmp_path / f"pred_{kind}"
        assert call("predict", "--checkpoint", str(ckpt), "--left", str(lp), "--right", str(rp), "--valid-iters",
                    "1", "--width", "native", "--format", "pfm", "--out", str(out)) == 0
        disp = stepreg.data.read_pfm(next(out.glob("*_disp.pfm")))
        labels = tmp_path / f"labels_{kind}"
        assert cli.main(["--model", "raft_stereo", "--config", "tiny", "--checkpoint", str(ckpt), "--estimator",
                         str(tmp_path / "est.pt"), "--device", "cpu", "--root", str(folder), "--out", str(labels),
                         "--left", str(lp), "--right", str(rp), "--valid-iters", "1", "--width", "native"]) == 0
        results[kind] = (disp, read_image(next(labels.rglob("*.png"))))
    np.testing.assert_array_equal(results["png"][0], results["float"][0])
    np.testing.assert_array_equal(results["png"][1], results["float"][1])


# --------------------------------------------------------------------------- 2, 6. paths by another name
def test_file_identity_sees_through_symlinks_dots_and_hard_links(tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "a.png").write_bytes(b"x")
    os.symlink(tmp_path / "data", tmp_path / "link")
    os.link(tmp_path / "data" / "a.png", tmp_path / "hard.png")
    same = [tmp_path / "data" / "a.png", tmp_path / "link" / "a.png", tmp_path / "data" / "." / "a.png",
            tmp_path / "link" / ".." / "data" / "a.png", tmp_path / "hard.png"]
    assert len({file_identity(p) for p in same}) == 1
    # a file that does not exist yet, under aliases of its folder
    assert file_identity(tmp_path / "link" / "new.png") == file_identity(tmp_path / "data" / "new.png")
    assert file_identity(tmp_path / "data" / "b.png") != file_identity(tmp_path / "data" / "a.png")


def _kitti(root: Path, n: int, bad: int = -1, size=(64, 128)):
    rng = np.random.default_rng(0)
    t = root / "training"
    for i in range(n):
        name = f"{i:06d}_10.png"
        for f in ("image_2", "image_3"):
            (t / f).mkdir(parents=True, exist_ok=True)
            write_image(t / f / name, rng.integers(0, 255, (*size, 3), dtype=np.uint8))
        (t / "disp_occ_0").mkdir(exist_ok=True)
        write_kitti_disp(t / "disp_occ_0" / name, rng.random(size) * 20 + 1, np.ones(size, bool))
        if i == bad:
            data = (t / "image_2" / name).read_bytes()
            (t / "image_2" / name).write_bytes(data[: len(data) // 3])
    return root


def _snapshot(folder: Path):
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("overwrite", [False, True])
def test_pseudo_labels_refuse_an_out_that_is_the_root_by_another_name(tmp_path, capsys, overwrite):
    from stepreg.cli import pseudo_labels as cli
    from stepreg.dape import EdgeEstimator

    root = _kitti(tmp_path / "DATA", 2)
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    torch.save(EdgeEstimator().state_dict(), tmp_path / "est.pt")
    os.symlink(root, tmp_path / "LINK")
    before = _snapshot(root)
    for out in (tmp_path / "LINK", root / "training" / ".."):
        argv = ["--model", "raft_stereo", "--config", "tiny", "--checkpoint", str(ckpt), "--estimator",
                str(tmp_path / "est.pt"), "--device", "cpu", "--root", str(root), "--out", str(out),
                "--left", str(root / "training/image_2/*.png"), "--right", str(root / "training/image_3/*.png"),
                "--valid-iters", "1"] + (["--overwrite"] if overwrite else [])
        assert cli.main(argv) == 2
        one_error_line(capsys.readouterr().err, "--out", "--root")
        assert _snapshot(root) == before  # nothing replaced, nothing added (not even a lock file)
    # the API says the same
    with pytest.raises(ValueError, match="out_dir"):
        engine.pseudo_labels.generate_pseudo_labels(
            RAFTStereo(RAFTStereoConfig.tiny()), EdgeEstimator(), [(root / "training/image_2/000000_10.png",
                                                                 root / "training/image_3/000000_10.png")],
            tmp_path / "LINK", root, iters=1)


def test_train_and_evaluate_refuse_an_out_that_is_the_root_by_another_name(tmp_path, capsys):
    root = _kitti(tmp_path / "DATA", 2)
    os.symlink(root, tmp_path / "LINK")
    before = _snapshot(root)
    assert call("train", "--model", "raft_stereo", "--config", "tiny", "--dataset", "kitti2015", "--root", str(root),
                "--crop", "32", "64", "--steps", "1", "--batch-size", "1", "--out", str(tmp_path / "LINK")) == 2
    one_error_line(capsys.readouterr().err, "--out", "--root")
    assert call("evaluate", "--dataset", "kitti2015", "--root", str(root), "--out", str(tmp_path / "LINK"),
                "--model", "raft_stereo", "--config", "tiny", "--valid-iters", "1") == 2
    one_error_line(capsys.readouterr().err, "--out", "--root")
    assert _snapshot(root) == before


def test_predict_refuses_outputs_that_are_its_inputs_by_another_name(tmp_path, capsys):
    data = tmp_path / "D"
    data.mkdir()
    img = _photo(size=(32, 48))
    write_image(data / "x.png", img)
    write_image(data / "x_color.png", img)  # the colour output of pair "x" would land on this input
    os.symlink(data, tmp_path / "LINK")
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    before = _snapshot(data)
    for out in (tmp_path / "LINK", data / "." / "sub" / ".."):
        assert call("predict", "--checkpoint", str(ckpt), "--left", str(data / "x.png"), "--right",
                    str(data / "x_color.png"), "--valid-iters", "1", "--width", "native", "--out", str(out)) == 2
        one_error_line(capsys.readouterr().err, "x_color.png", "--out")
    assert _snapshot(data) == before


# --------------------------------------------------------------------------- 7. other programs' temporaries
def test_taking_a_folder_keeps_temporaries_that_are_not_ours(tmp_path):
    real = tmp_path / "real"
    real.mkdir()
    os.symlink(real, tmp_path / "out")
    theirs = [".notes.txt.Ab3dE6gH.tmp", ".checkpoint.pt.abcd1234.tmp", ".x.tmp"]
    for name in theirs:
        (real / name).write_bytes(b"someone else's")
    (real / ".model.pt.stepreg-Zz09_aQw.tmp").write_bytes(b"ours, torn")
    with engine.outputs.OutputFolder(tmp_path / "out") as held:
        assert held.stale_removed == 1
    assert sorted(os.listdir(real)) == sorted(theirs)


def test_atomic_write_temporaries_carry_the_project_mark(tmp_path, monkeypatch):
    seen = []
    real_replace = os.replace
    monkeypatch.setattr(os, "replace", lambda a, b: (seen.append(Path(a).name), real_replace(a, b)))
    stepreg.data.io.atomic_write(tmp_path / "f.json", b"{}")
    assert len(seen) == 1 and seen[0].startswith(".f.json.stepreg-") and seen[0].endswith(".tmp")


# --------------------------------------------------------------------------- 4. complex tensors
B, H, W = 1, 16, 32


def _c(x):
    return torch.complex(x, torch.zeros_like(x))


def _complex_cases():
    gt = torch.rand(B, 1, H, W) * 10 + 1
    p = [torch.rand(B, 1, H, W) * 10 for _ in range(2)]
    low = [torch.rand(B, 1, H // 4, W // 4) for _ in range(2)]
    paper = StepwiseConfig.paper("raft_stereo")
    e = torch.rand(B, 1, H, W)
    return {
        "segment_targets:prev": lambda: targets.segment_targets(_c(p[0]), gt, 1.0),
        "segment_targets:gt": lambda: targets.segment_targets(p[0], _c(gt), 1.0),
        "clip_targets:prev_low": lambda: targets.clip_targets(_c(low[0]), low[1], 1.0),
        "downsample_disparity:gt": lambda: targets.downsample_disparity(_c(gt), (4, 8)),
        "balanced_weight:x": lambda: weights.balanced_weight(_c(gt)),
        "cb_l1_loss:input": lambda: stepreg.cb_l1_loss(_c(gt), gt),
        "cb_l1_loss:weight_from": lambda: stepreg.cb_l1_loss(gt, gt, weight_from=_c(gt)),
        "cb_smooth_l1_loss:target": lambda: stepreg.cb_smooth_l1_loss(gt, _c(gt)),
        "sequence_loss:input[0]": lambda: stepreg.sequence_loss([_c(q) for q in p], gt),
        "sequence_loss:input": lambda: stepreg.sequence_loss(_c(torch.stack(p)), gt),
        "sequence_loss:target": lambda: stepreg.sequence_loss(p, _c(gt)),
        "stepwise_loss:input[0]": lambda: stepreg.stepwise_loss([_c(q) for q in p], gt, prevs=low, deltas=low,
                                                                config=paper),
        "stepwise_loss:target": lambda: stepreg.stepwise_loss(p, _c(gt), prevs=low, deltas=low, config=paper),
        "stepwise_loss:valid": lambda: stepreg.stepwise_loss(p, gt, _c(gt), prevs=low, deltas=low, config=paper),
        "stepwise_loss:deltas[0]": lambda: stepreg.stepwise_loss(p, gt, prevs=low, deltas=[_c(d) for d in low],
                                                                 config=paper),
        "stepwise_loss:init": lambda: stepreg.stepwise_loss(p, gt, init=_c(gt), prevs=low, deltas=low, config=paper),
        "StepwiseLoss:input": lambda: stepreg.StepwiseLoss(paper)(_c(torch.stack(p)), gt, prevs=low, deltas=low),
        "SequenceLoss:input[0]": lambda: stepreg.SequenceLoss()([_c(q) for q in p], gt),
        "check_inputs:input[0]": lambda: stepreg.check_inputs([_c(q) for q in p], gt),
        "disparity_metrics:pred": lambda: metrics.disparity_metrics(_c(gt), gt),
        "training_metrics:pred": lambda: stepreg.training_metrics([_c(q) for q in p], gt),
        "prewitt:disp": lambda: dape.prewitt(_c(gt)),
        "edge_target:disp": lambda: dape.edge_target(_c(gt)),
        "edge_estimator_loss:edge_pred": lambda: dape.edge_estimator_loss(_c(e), gt),
        "edge_estimator_bce_loss:edge_pred": lambda: dape.edge_estimator_bce_loss(_c(e), gt),
        "background_mask:edge_map": lambda: dape.background_mask(_c(e)),
        "edge_aware_loss:preds[0]": lambda: dape.edge_aware_loss([_c(q) for q in p], e),
        "edge_aware_loss:pseudo_edge": lambda: dape.edge_aware_loss(p, _c(e)),
    }


@pytest.mark.parametrize("case", sorted(_complex_cases()))
def test_complex_tensors_are_a_type_error_naming_the_argument(case):
    fn, arg = _complex_cases()[case], case.split(":")[1]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "discards the imaginary part" on the way
        with pytest.raises(TypeError, match=rf"^{re.escape(arg)} must be a real tensor"):
            fn()


# --------------------------------------------------------------------------- 5. the flow convention
def _raft_raw_pair():
    """A RAFT-Stereo-like raw output (flow = -disparity) near a positive ground truth."""
    g = torch.Generator().manual_seed(0)
    gt = torch.rand(2, 1, 32, 64, generator=g) * 40 + 2
    disp = [gt + torch.randn(gt.shape, generator=g) for _ in range(3)]
    return gt, disp, [-d for d in disp]


def test_check_inputs_tells_flow_from_disparity():
    gt, disp, flow = _raft_raw_pair()
    stepreg.check_inputs(disp, gt)  # disparity: passes
    stepreg.check_inputs(flow, -gt)  # both negated: the same loss, passes
    stepreg.check_inputs([torch.randn_like(gt) * 0.1], gt)  # an untrained model's near-zero outputs: cannot tell
    stepreg.check_inputs([torch.randn_like(gt) * 10], gt)  # mixed signs: cannot tell
    with pytest.raises(ValueError, match=r"input\[-1\] has the opposite sign .* -input"):
        stepreg.check_inputs(flow, gt)
    with pytest.raises(ValueError, match="^init has the opposite sign"):
        stepreg.check_inputs(disp, gt, init=-gt)
    with pytest.raises(ValueError, match=r"input\[1\] is not finite"):
        stepreg.check_inputs([disp[0], disp[1] * math.nan, disp[2]], gt)
    out = stepreg.StepwiseOutput(None, flow, [d[..., ::4, ::4] for d in flow], [d[..., ::4, ::4] for d in flow], 4)
    with pytest.raises(ValueError, match="opposite sign"):
        stepreg.check_inputs(out, gt)
    with pytest.warns(UserWarning, match="no pixel of target counts"):  # KITTI's PNG values not divided by 256
        stepreg.check_inputs(disp, gt * 256, max_disp=192)


@pytest.mark.parametrize("module", ["stepwise", "sequence"])
def test_the_modules_check_their_first_call_only(module, monkeypatch):
    gt, disp, flow = _raft_raw_pair()

    def criterion(**kw):
        return (stepreg.StepwiseLoss(StepwiseConfig.paper("raft_stereo", low_res=False), **kw)
                if module == "stepwise" else stepreg.SequenceLoss(**kw))

    with pytest.raises(ValueError, match="opposite sign"):
        criterion()(flow, gt)
    # the loss of flow is another number than that of disparity, silently: what the check is for
    quiet = criterion(check_first_call=False)
    assert float(quiet(flow, gt)) != pytest.approx(float(quiet(disp, gt)))
    # after a first call that passes, no call looks again (no host sync per step)
    looks = []
    home = stepreg.losses.stepwise if module == "stepwise" else stepreg.losses.sequence
    real = home.check_inputs
    monkeypatch.setattr(home, "check_inputs", lambda *a, **k: (looks.append(1), real(*a, **k))[1])
    checked = criterion()
    for _ in range(3):
        checked(disp, gt)
    assert looks == [1]


# --------------------------------------------------------------------------- 8. autocast
def _loss_cases():
    torch.manual_seed(0)
    gt = torch.rand(2, 1, 32, 64) * 40 + 1
    valid = gt > 3
    preds = [(gt + 3 * torch.randn_like(gt)).requires_grad_() for _ in range(3)]
    prevs = [gt[..., ::4, ::4] / 4 + torch.randn(2, 1, 8, 16) for _ in range(3)]
    deltas = [torch.randn(2, 1, 8, 16, requires_grad=True) for _ in range(3)]
    init = (gt + 5 * torch.randn_like(gt)).requires_grad_()
    edge = torch.rand(2, 1, 32, 64)
    cases = {f"stepwise_loss[{p}]": (lambda c=getattr(StepwiseConfig, p)("igev_stereo"): stepreg.stepwise_loss(
        preds, gt, valid, init=init, prevs=prevs, deltas=deltas, config=c)) for p in ("paper", "reference", "baseline",
                                                                                     "dape")}
    cases.update({
        "StepwiseLoss": lambda: stepreg.StepwiseLoss(StepwiseConfig.paper("igev_stereo"))(
            preds, gt, valid, init=init, prevs=prevs, deltas=deltas),
        "sequence_loss": lambda: stepreg.sequence_loss(preds, gt, valid),
        "SequenceLoss": lambda: stepreg.SequenceLoss()(preds, gt, valid),
        "cb_l1_loss": lambda: stepreg.cb_l1_loss(preds[0], gt, valid),
        "cb_smooth_l1_loss": lambda: stepreg.cb_smooth_l1_loss(preds[0], gt, valid),
        "CBL1Loss": lambda: stepreg.CBL1Loss()(preds[0], gt, valid),
        "edge_estimator_loss": lambda: dape.edge_estimator_loss(edge, gt, valid),
        "edge_estimator_bce_loss": lambda: dape.edge_estimator_bce_loss(edge.clamp(0.01, 0.99), gt, valid),
        "edge_aware_loss": lambda: dape.edge_aware_loss(preds, edge, init=init),
        "EdgeAwareLoss": lambda: dape.EdgeAwareLoss()(preds, edge, init=init),
        "prewitt": lambda: dape.prewitt(preds[0]).sum(),
        "training_metrics": lambda: stepreg.training_metrics(preds, gt, valid)["epe"],
    })
    return cases


@pytest.mark.parametrize("case", sorted(_loss_cases()))
def test_every_loss_under_cpu_autocast_gives_the_plain_number_in_float32(case):
    fn = _loss_cases()[case]
    plain = fn()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        under = fn()
    under = torch.as_tensor(under)
    assert under.dtype == torch.float32, case
    assert torch.equal(under.detach(), torch.as_tensor(plain).detach()), case


# --------------------------------------------------------------------------- 9, 14. saved values
@pytest.mark.parametrize("field, value", [
    ("crop", [32]), ("crop", [32, 64, 96]), ("crop", 32), ("crop", [0, 64]), ("crop", [64, 10 ** 9]),
    ("scene_width", 1e9), ("scene_width", 2.0), ("m", 1e9), ("m", -1.0), ("seed", -3), ("model", 7),
])
def test_a_checkpoint_config_is_checked_for_type_arity_and_range_at_load(tmp_path, capsys, field, value):
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt", **{field: value})
    write_image(tmp_path / "a.png", _photo(size=(32, 48)))
    assert call("predict", "--checkpoint", str(ckpt), "--left", str(tmp_path / "a.png"), "--right",
                str(tmp_path / "a.png"), "--valid-iters", "1", "--out", str(tmp_path / "out")) == 2
    one_error_line(capsys.readouterr().err, field)
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").glob("*_disp*"))


def _started_run(tmp_path: Path) -> Path:
    out = tmp_path / "run"
    assert call("train", "--model", "raft_stereo", "--config", "tiny", "--crop", "32", "64", "--train-iters", "1",
                "--synthetic-samples", "4", "--val-every", "0", "--steps", "1", "--batch-size", "1",
                "--no-tensorboard", "--progress", "plain", "--out", str(out)) == 0
    (out / "checkpoint.pt").unlink()  # resume from config.json
    return out


@pytest.mark.parametrize("field, value", [("crop", [32]), ("crop", [32, 64, 96]), ("crop", [0, 0]),
                                          ("steps", 0), ("lr", -1.0), ("batch_size", [2]), ("train_iters", "2")])
def test_resume_checks_every_saved_setting_for_type_arity_and_range(tmp_path, capsys, field, value):
    out = _started_run(tmp_path)
    config = json.loads((out / "config.json").read_text())
    config[field] = value
    (out / "config.json").write_text(json.dumps(config))
    capsys.readouterr()
    assert call("train", "--out", str(out), "--resume") == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and field.replace("_", "-") in err.replace("_", "-"), err


def test_an_absurd_width_flag_is_refused(tmp_path, capsys):
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    write_image(tmp_path / "L.png", _photo(size=(32, 48)))
    assert call("predict", "--checkpoint", str(ckpt), "--left", str(tmp_path / "L.png"), "--right",
                str(tmp_path / "L.png"), "--width", "1000000000", "--out", str(tmp_path / "out")) == 2
    one_error_line(capsys.readouterr().err, "--width")


# --------------------------------------------------------------------------- 10. unreadable data mid-run
KITTI_RUN = ["--model", "raft_stereo", "--config", "tiny", "--dataset", "kitti2015", "--crop", "32", "64",
             "--steps", "6", "--batch-size", "1", "--train-iters", "1", "--val-samples", "0", "--log-every", "1",
             "--ckpt-every", "1", "--no-tensorboard", "--progress", "plain", "--seed", "3"]


@pytest.mark.e2e
@pytest.mark.parametrize("workers", ["0", "1"])
def test_an_unreadable_image_mid_run_is_one_line_naming_it_and_the_checkpoint(tmp_path, capsys, workers):
    root = _kitti(tmp_path / "k", 6, bad=2)
    out = tmp_path / "out"
    assert call("train", *KITTI_RUN, "--root", str(root), "--out", str(out), "--num-workers", workers) == 2
    err = capsys.readouterr().err
    one_error_line(err, "000002_10.png", "--skip-unreadable")
    line = [x for x in err.splitlines() if "error:" in x][-1]
    ckpt = out / "checkpoint.pt"
    assert str(ckpt) in line and ckpt.exists()
    step = torch.load(ckpt, weights_only=False)["step"]
    assert f"(step {step})" in line
    # replaced, the run continues from that checkpoint
    _kitti(tmp_path / "fixed", 6)
    shutil.copy(tmp_path / "fixed/training/image_2/000002_10.png", root / "training/image_2/000002_10.png")
    assert call("train", "--out", str(out), "--resume", "--num-workers", workers) == 0


@pytest.mark.e2e
def test_skip_unreadable_trains_on_and_counts_what_it_skipped(tmp_path, capsys):
    root = _kitti(tmp_path / "k", 6, bad=2)
    out = tmp_path / "out"
    assert call("train", *KITTI_RUN, "--root", str(root), "--out", str(out), "--skip-unreadable") == 0
    text = capsys.readouterr().out
    skipped = [x for x in text.splitlines() if x.startswith("skipped an unreadable")]
    assert skipped and all("000002_10.png" in x for x in skipped)
    assert f"{len(skipped)} unreadable items skipped" in text
    logged = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert sum("unreadable" in x for x in logged) == len(skipped)


def test_training_set_marks_or_replaces_an_unreadable_item(tmp_path):
    root = _kitti(tmp_path / "k", 4, bad=1)
    base = engine.build_dataset("kitti2015", root)
    strict = engine.data.TrainingSet(base)
    assert set(strict[1]) == {"unreadable"} and "000001_10.png" in strict[1]["unreadable"][0]
    lenient = engine.data.TrainingSet(base, skip_unreadable=True)
    item = lenient[1]
    assert torch.equal(item["left"], strict[2]["left"]) and "000001_10.png" in item["unreadable"][0]
    batch = engine.data.collate([strict[0], strict[1]])
    assert set(batch) == {"unreadable"}
    assert engine.data.collate([strict[0], strict[2]])["unreadable"] == []


def test_evaluate_names_an_unreadable_file(tmp_path, capsys):
    root = _kitti(tmp_path / "k", 3, bad=1)
    assert call("evaluate", "--dataset", "kitti2015", "--root", str(root), "--out", str(tmp_path / "out"),
                "--model", "raft_stereo", "--config", "tiny", "--valid-iters", "1") == 2
    one_error_line(capsys.readouterr().err, "000001_10.png")


# --------------------------------------------------------------------------- 11-13. tiny inputs, empty batches
SMALL = [(1, 1), (7, 9), (40, 24), (8, 8), (32, 8), (3, 100)]


@pytest.mark.parametrize("family", ["raft_stereo", "igev_stereo"])
def test_predict_takes_any_size_and_an_empty_batch(family):
    model = engine.build_model(family, "tiny").eval()
    for h, w in SMALL:
        x = torch.rand(1, 3, h, w) * 255
        assert engine.predict(model, x, x, iters=1).shape == (1, 1, h, w), (h, w)
        edge = engine.predict_edge(model, dape.EdgeEstimator().eval(), x, x, iters=1)
        assert edge.shape == (1, 1, h, w)
    empty = torch.zeros(0, 3, 32, 64)
    assert engine.predict(model, empty, empty, iters=1).shape == (0, 1, 32, 64)
    assert engine.predict_edge(model, dape.EdgeEstimator().eval(), empty, empty, iters=1).shape == (0, 1, 32, 64)


@pytest.mark.parametrize("preset", RAFT_STEREO.presets)
def test_raft_stereo_minimum_size_is_the_one_its_layers_need(preset):
    model = RAFT_STEREO.build(preset).eval()
    (h, w), m = RAFT_STEREO.min_size(model), RAFT_STEREO.multiple(model)
    x = torch.rand(1, 3, h, w) * 255
    with torch.no_grad():
        model(x, x, iters=1, test_mode=True)  # runs at its minimum
        if w > m:  # one multiple narrower: the correlation pyramid has no pixel left
            narrow = torch.rand(1, 3, h, w - m) * 255
            with pytest.raises(ValueError, match=rf"{h}x{w} at least"):
                model(narrow, narrow, iters=1, test_mode=True)


def test_a_measured_model_too_small_for_an_input_is_padded_and_the_size_recorded():
    class Port(RAFTStereo):  # not this package's class: its facts are measured
        pass

    torch.manual_seed(0)
    model = Port(RAFTStereoConfig.tiny()).eval()
    facts = stepreg.adapters.facts_of(model, kind="raft_stereo")
    assert facts.min_size is None and facts.runs_at is not None
    x = torch.rand(1, 3, 7, 9) * 255
    assert engine.predict(model, x, x, iters=1, kind="raft_stereo").shape == (1, 1, 7, 9)
    assert facts.min_size == facts.runs_at and facts.source["min_size"] == "measured"


@pytest.mark.parametrize("cls, cfg", [(RAFTStereo, RAFTStereoConfig.tiny), (IGEVStereo, IGEVStereoConfig.tiny)])
def test_wrap_and_the_models_name_the_size_they_need(cls, cfg):
    model = cls(cfg()).train()
    net = wrap(model)
    for shape in [(1, 3, 7, 9), (1, 3, 32, 8), (1, 3, 1, 1)]:
        x = torch.rand(shape) * 255
        with pytest.raises(ValueError, match=r"at least.*multiples of \d+"):
            net(x, x, iters=1)
        with pytest.raises(ValueError, match="at least"):
            model(x, x, iters=1)
    empty = torch.zeros(0, 3, 32, 64)
    with pytest.raises(ValueError, match="empty batch"):
        net(empty, empty, iters=1)
    with pytest.raises(ValueError, match="empty batch"):
        model(empty, empty, iters=1)
