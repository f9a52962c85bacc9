"""Tests of the vendored IGEV-Stereo (stepreg.adapters.igev_stereo) and its MobileNetV2 trunk.

The reference test loads weights seeded from every state-dict key (the rule of
tests/data: see ``seeded_state_dict``) and compares with the outputs the
upstream code (gangweiX/IGEV, CPU, torch 2.13) produced for the same weights.
"""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from stepreg.adapters.igev_stereo import IGEVStereo, IGEVStereoConfig, mobilenetv2
from stepreg.adapters.igev_stereo.mobilenetv2 import MobileNetV2Trunk, load_timm_mobilenetv2, timm_key_to_trunk_key
from seeding import seeded_state_dict, seeded_tensor  # the fixtures' weight rule (tests/seeding.py)

DATA = Path(__file__).parent / "data"
SPEC = json.loads((DATA / "upstream_state_dicts.json").read_text())["igev_stereo_default"]


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # The CI / dev CPUs are small and shared: one intra-op thread avoids
    # oversubscription (restored afterwards for other test modules).
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-12)).item()


@pytest.fixture(scope="module")
def reference_model() -> IGEVStereo:
    model = IGEVStereo(IGEVStereoConfig.default())
    model.load_state_dict(seeded_state_dict(SPEC["state_dict"]), strict=True)
    return model


@pytest.fixture(scope="module")
def reference() -> dict:
    return torch.load(DATA / "igev_stereo_default.pt", weights_only=True)


def _images(batch: int = 2, height: int = 64, width: int = 128, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    left = torch.rand(batch, 3, height, width, generator=g) * 255
    right = torch.roll(left, shifts=-3, dims=-1)  # a 3-pixel disparity, roughly
    return left, right


# ---------------------------------------------------------------------------
# Architecture: names, shapes, parameter count
# ---------------------------------------------------------------------------
def test_default_config_matches_upstream_arguments():
    cfg = IGEVStereoConfig.default()
    for name, value in SPEC["config"].items():
        if hasattr(cfg, name):
            expected = tuple(value) if isinstance(value, list) else value
            assert getattr(cfg, name) == expected, name
    assert cfg.geo_feature_dim == 162
    assert cfg.feature_channels == (48, 64, 192, 160)


def test_state_dict_names_shapes_and_order_match_checkpoint():
    model = IGEVStereo(IGEVStereoConfig.default())
    ours = {k: list(v.shape) for k, v in model.state_dict().items()}
    assert list(ours) == list(SPEC["state_dict"])  # same keys, upstream order
    assert ours == SPEC["state_dict"]
    model.load_state_dict(seeded_state_dict(SPEC["state_dict"]), strict=True)


def test_parameter_count():
    model = IGEVStereo(IGEVStereoConfig.default())
    n = sum(p.numel() for p in model.parameters())
    assert n == SPEC["num_parameters"] == 12_598_114


# ---------------------------------------------------------------------------
# Reference outputs of the upstream code
# ---------------------------------------------------------------------------
def test_training_outputs_match_upstream(reference_model, reference):
    reference_model.train()  # BatchNorm with batch statistics, as the fixture
    with torch.no_grad():
        init, preds = reference_model(reference["left"], reference["right"], iters=int(reference["iters"]))
    assert len(preds) == int(reference["iters"])
    assert rel_err(init, reference["train_init"]) < 1e-4
    assert rel_err(torch.stack(preds), reference["train_preds"]) < 1e-4


def test_test_mode_output_matches_upstream(reference_model, reference):
    reference_model.eval()
    with torch.no_grad():
        disp = reference_model(reference["left"], reference["right"], iters=int(reference["iters"]), test_mode=True)
    assert disp.shape == reference["test_up"].shape
    assert rel_err(disp, reference["test_up"]) < 1e-4


# ---------------------------------------------------------------------------
# Tiny preset: shapes, types, gradients, determinism
# ---------------------------------------------------------------------------
def test_tiny_training_shapes_and_gradients():
    torch.manual_seed(0)
    model = IGEVStereo(IGEVStereoConfig.tiny()).train()
    left, right = _images()
    init, preds = model(left, right, iters=3)
    assert isinstance(preds, list) and len(preds) == 3
    for t in (init, *preds):
        assert t.shape == (2, 1, 64, 128) and t.dtype == torch.float32
        assert torch.isfinite(t).all()
    gt = torch.full_like(init, 5.0)
    loss = F.smooth_l1_loss(init, gt) + sum((p - gt).abs().mean() for p in preds)
    loss.backward()
    assert model.update_block.disp_head.conv2.weight.grad is not None
    assert model.feature.conv_stem.weight.grad is not None
    assert model.classifier.weight.grad is not None


def test_tiny_test_mode_shape():
    torch.manual_seed(0)
    model = IGEVStereo(IGEVStereoConfig.tiny()).eval()
    left, right = _images(batch=1)
    with torch.no_grad():
        disp = model(left, right, iters=2, test_mode=True)
    assert isinstance(disp, torch.Tensor)
    assert disp.shape == (1, 1, 64, 128) and disp.dtype == torch.float32


@pytest.mark.parametrize(
    "overrides",
    [{"n_gru_layers": 1}, {"n_gru_layers": 2, "corr_levels": 1}, {"hidden_dims": (8, 12, 16), "corr_radius": 2}],
)
def test_tiny_variants_run(overrides):
    torch.manual_seed(0)
    cfg = dataclasses.replace(IGEVStereoConfig.tiny(), **overrides)
    model = IGEVStereo(cfg).train()
    left, right = _images(batch=1, height=64, width=96)
    init, preds = model(left, right, iters=2)
    assert init.shape == preds[-1].shape == (1, 1, 64, 96)
    preds[-1].mean().backward()


def test_deterministic():
    torch.manual_seed(0)
    model = IGEVStereo(IGEVStereoConfig.tiny())
    left, right = _images(batch=1)
    with torch.no_grad():
        model.eval()
        a = model(left, right, iters=2, test_mode=True)
        b = model(left, right, iters=2, test_mode=True)
        model.train()
        init_a, preds_a = model(left, right, iters=2)
        init_b, preds_b = model(left, right, iters=2)
    assert torch.equal(a, b)
    assert torch.equal(init_a, init_b) and all(torch.equal(p, q) for p, q in zip(preds_a, preds_b))


def test_mixed_precision_is_a_no_op_on_cpu():
    torch.manual_seed(0)
    plain = IGEVStereo(IGEVStereoConfig.tiny()).eval()
    mixed_cfg = dataclasses.replace(IGEVStereoConfig.tiny(), mixed_precision=True, precision_dtype="bfloat16")
    mixed = IGEVStereo(mixed_cfg).eval()
    mixed.load_state_dict(plain.state_dict())
    left, right = _images(batch=1)
    with torch.no_grad():
        a = plain(left, right, iters=2, test_mode=True)
        b = mixed(left, right, iters=2, test_mode=True)
    assert b.dtype == torch.float32 and torch.equal(a, b)


def test_update_block_hook_sees_positional_inputs_and_its_delta_is_used():
    """A forward hook may read (geo_feat, disp) from args[2:4] and replace delta_disp."""
    torch.manual_seed(0)
    cfg = IGEVStereoConfig.tiny()
    model = IGEVStereo(cfg).eval()
    seen: list[torch.Tensor] = []

    def hook(module, args, output):
        geo_feat, disp = args[2], args[3]
        assert geo_feat.shape == (1, cfg.geo_feature_dim, 16, 32)
        seen.append(disp.clone())
        net, mask_feat, _ = output
        return net, mask_feat, torch.full_like(disp, 0.5)

    handle = model.update_block.register_forward_hook(hook)
    try:
        left, right = _images(batch=1)
        with torch.no_grad():
            model(left, right, iters=4, test_mode=True)
    finally:
        handle.remove()
    assert len(seen) == 4
    for k, disp in enumerate(seen):
        torch.testing.assert_close(disp, seen[0] + 0.5 * k)


# ---------------------------------------------------------------------------
# Input and config validation
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(1, 3, 64, 120), (1, 3, 48, 128)])
def test_sides_not_multiple_of_32_raise(shape):
    model = IGEVStereo(IGEVStereoConfig.tiny())
    x = torch.zeros(shape)
    with pytest.raises(ValueError, match=r"multiples of 32.*" + str(shape[2])):
        model(x, x)


def test_mismatched_images_raise():
    model = IGEVStereo(IGEVStereoConfig.tiny())
    with pytest.raises(ValueError, match="differ"):
        model(torch.zeros(1, 3, 64, 64), torch.zeros(1, 3, 64, 96))


@pytest.mark.parametrize(
    "field, value",
    [
        ("hidden_dims", (128, 128)),
        ("hidden_dims", (128, 0, 128)),
        ("n_gru_layers", 4),
        ("n_downsample", 3),
        ("corr_levels", 0),
        ("corr_radius", -1),
        ("max_disp", 100),
        ("precision_dtype", "float64"),
        ("backbone_width", 0.0),
        ("volume_groups", 5),
        ("motion_dims", (64, 64)),
        ("spx_dim", 0),
    ],
)
def test_bad_config_raises(field, value):
    with pytest.raises(ValueError, match=field) as info:
        IGEVStereoConfig(**{field: value})
    assert repr(value) in str(info.value) or str(value) in str(info.value)


@pytest.mark.parametrize(
    "field, value",
    [
        ("mixed_precision", "yes"),
        ("max_disp", 192.0),
        ("n_gru_layers", True),
        ("hidden_dims", 128),
        ("stem_dims", (32, 48.0)),
        ("backbone_width", True),
    ],
)
def test_config_of_the_wrong_type_raises_type_error(field, value):
    with pytest.raises(TypeError, match=field) as info:
        IGEVStereoConfig.default(**{field: value})
    assert repr(value) in str(info.value)


def test_config_presets_take_overrides_and_configs_are_frozen():
    cfg = IGEVStereoConfig.tiny(n_gru_layers=1, hidden_dims=[8, 8, 8])
    assert (cfg.n_gru_layers, cfg.hidden_dims, cfg.max_disp) == (1, (8, 8, 8), 64)
    assert IGEVStereoConfig.default(max_disp=256).max_disp == 256
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.max_disp = 128  # type: ignore[misc]
    assert cfg.replace(corr_levels=1).corr_levels == 1
    with pytest.raises(ValueError, match="max_disp"):
        cfg.replace(max_disp=100)
    with pytest.raises(TypeError, match="unknown IGEVStereoConfig field"):
        IGEVStereoConfig.tiny(maxdisp=64)
    with pytest.raises(TypeError, match="from_args"):
        IGEVStereo(SPEC["config"])


def test_config_from_upstream_args():
    cfg = IGEVStereoConfig.from_args(SPEC["config"])  # has extra upstream keys
    assert cfg == IGEVStereoConfig.default()
    assert IGEVStereoConfig.from_args(argparse.Namespace(**SPEC["config"])) == cfg


def test_flow_init_is_ignored_with_a_warning():
    torch.manual_seed(0)
    model = IGEVStereo(IGEVStereoConfig.tiny()).eval()
    left, right = _images(batch=1)
    with torch.no_grad():
        plain = model(left, right, iters=1, test_mode=True)
        with pytest.warns(UserWarning, match="flow_init"):
            warm = model(left, right, iters=1, test_mode=True, flow_init=torch.ones(1, 1, 16, 32))
    assert torch.equal(plain, warm)


# ---------------------------------------------------------------------------
# MobileNetV2 trunk and the timm loader
# ---------------------------------------------------------------------------
# timm mobilenetv2_100, written out here independently of the implementation:
# (block type, repeats, stride, expansion, out channels) for stages 0-6.
_TIMM_ARCH = [("ds", 1, 1, 1, 16), ("ir", 2, 2, 6, 24), ("ir", 3, 2, 6, 32), ("ir", 4, 2, 6, 64),
              ("ir", 3, 1, 6, 96), ("ir", 3, 2, 6, 160), ("ir", 1, 1, 6, 320)]


def _bn(prefix: str, ch: int) -> dict[str, list[int]]:
    return {f"{prefix}.weight": [ch], f"{prefix}.bias": [ch], f"{prefix}.running_mean": [ch],
            f"{prefix}.running_var": [ch], f"{prefix}.num_batches_tracked": []}


def timm_mobilenetv2_100_shapes() -> dict[str, list[int]]:
    """Key -> shape of timm's ``mobilenetv2_100`` state dict (classifier included)."""
    shapes: dict[str, list[int]] = {"conv_stem.weight": [32, 3, 3, 3], **_bn("bn1", 32)}
    in_ch = 32
    for s, (kind, repeats, _, exp, out_ch) in enumerate(_TIMM_ARCH):
        for j in range(repeats):
            p = f"blocks.{s}.{j}"
            if kind == "ds":
                shapes.update({f"{p}.conv_dw.weight": [in_ch, 1, 3, 3], **_bn(f"{p}.bn1", in_ch),
                               f"{p}.conv_pw.weight": [out_ch, in_ch, 1, 1], **_bn(f"{p}.bn2", out_ch)})
            else:
                mid = in_ch * exp
                shapes.update({f"{p}.conv_pw.weight": [mid, in_ch, 1, 1], **_bn(f"{p}.bn1", mid),
                               f"{p}.conv_dw.weight": [mid, 1, 3, 3], **_bn(f"{p}.bn2", mid),
                               f"{p}.conv_pwl.weight": [out_ch, mid, 1, 1], **_bn(f"{p}.bn3", out_ch)})
            in_ch = out_ch
    shapes.update({"conv_head.weight": [1280, 320, 1, 1], **_bn("bn2", 1280),
                   "classifier.weight": [1000, 1280], "classifier.bias": [1000]})
    return shapes


def test_timm_layout_maps_onto_checkpoint_feature_keys():
    mapped = {timm_key_to_trunk_key(k): v for k, v in timm_mobilenetv2_100_shapes().items()}
    mapped.pop(None)
    checkpoint_trunk = {k[len("feature."):]: v for k, v in SPEC["state_dict"].items()
                        if k.startswith("feature.") and not k.startswith(("feature.deconv", "feature.conv4"))}
    assert mapped == checkpoint_trunk


def test_load_timm_mobilenetv2_copies_trunk_and_ignores_head():
    timm_sd = {k: seeded_tensor("timm." + k, v) for k, v in timm_mobilenetv2_100_shapes().items()}
    model = IGEVStereo(IGEVStereoConfig.default())
    decoder_before = model.feature.deconv32_16.conv1.conv.weight.clone()
    report = load_timm_mobilenetv2(model, timm_sd)

    sd = model.state_dict()
    assert torch.equal(sd["feature.conv_stem.weight"], timm_sd["conv_stem.weight"])
    assert torch.equal(sd["feature.bn1.running_var"], timm_sd["bn1.running_var"])
    assert torch.equal(sd["feature.block0.0.0.conv_pw.weight"], timm_sd["blocks.0.0.conv_pw.weight"])
    assert torch.equal(sd["feature.block3.1.2.conv_pwl.weight"], timm_sd["blocks.4.2.conv_pwl.weight"])
    assert torch.equal(sd["feature.block4.0.0.bn3.bias"], timm_sd["blocks.5.0.bn3.bias"])
    assert torch.equal(model.feature.deconv32_16.conv1.conv.weight, decoder_before)  # decoder untouched
    assert len(report.loaded) == len([k for k in SPEC["state_dict"] if k.startswith("feature.")
                                      and not k.startswith(("feature.deconv", "feature.conv4"))])
    assert {"conv_head.weight", "classifier.bias", "bn2.weight", "blocks.6.0.conv_pw.weight"} <= set(report.ignored)

    # The trunk alone (DataParallel prefix allowed) gives the same tensors.
    trunk = MobileNetV2Trunk()
    load_timm_mobilenetv2(trunk, {"module." + k: v for k, v in timm_sd.items()})
    assert torch.equal(trunk.block2[0][1].conv_dw.weight, timm_sd["blocks.2.1.conv_dw.weight"])


def test_load_timm_mobilenetv2_errors():
    timm_sd = {k: torch.zeros(v) for k, v in timm_mobilenetv2_100_shapes().items()}
    trunk = MobileNetV2Trunk()
    bad_shape = dict(timm_sd, **{"blocks.1.0.conv_pw.weight": torch.zeros(8, 16, 1, 1)})
    with pytest.raises(ValueError, match="blocks.1.0.conv_pw.weight"):
        load_timm_mobilenetv2(trunk, bad_shape)
    missing = {k: v for k, v in timm_sd.items() if not k.startswith("blocks.3.")}
    with pytest.raises(KeyError, match="block3"):
        load_timm_mobilenetv2(trunk, missing)
    with pytest.raises(TypeError):
        load_timm_mobilenetv2(torch.nn.Linear(2, 2), timm_sd)


def test_trunk_is_timm_free_and_matches_timm_blocks():
    source = inspect.getsource(mobilenetv2)
    assert "import timm" not in source and "from timm" not in source
    trunk = MobileNetV2Trunk().eval()
    x = torch.randn(1, 3, 64, 64)
    feats = trunk.forward_pyramid(x)
    assert [tuple(f.shape[1:]) for f in feats] == [(16, 32, 32), (24, 16, 16), (32, 8, 8), (96, 4, 4), (160, 2, 2)]
    # bn1 is BatchNorm followed by ReLU6.
    stem = trunk.bn1(trunk.conv_stem(x))
    assert stem.min() >= 0 and stem.max() <= 6
