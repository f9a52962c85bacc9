"""Thin adapters: SRU hook, update recorder, wrap -> stepwise_loss, checkpoints."""
import os
import re

import pytest
import torch

import stepreg
from stepreg.adapters import attach_sru, facts_of, feature_channels, load_checkpoint, wrap
from stepreg.adapters.igev_stereo import IGEVStereo, IGEVStereoConfig
from stepreg.adapters.raft_stereo import RAFTStereo, RAFTStereoConfig
from stepreg.dape import EdgeEstimator
from stepreg.hooks import UpdateRecorder

H, W = 64, 128


def images(seed=0, b=2):
    g = torch.Generator().manual_seed(seed)
    left = torch.rand(b, 3, H, W, generator=g) * 255
    right = torch.roll(left, shifts=-6, dims=-1)
    return left, right


def build(kind, seed=0):
    torch.manual_seed(seed)
    if kind == "raft_stereo":
        return RAFTStereo(RAFTStereoConfig.tiny())
    return IGEVStereo(IGEVStereoConfig.tiny())


KINDS = ["raft_stereo", "igev_stereo"]
M = {"raft_stereo": 5.0, "igev_stereo": 2.0}


@pytest.mark.parametrize("kind", KINDS)
def test_wrap_gives_consistent_low_res_records(kind):
    model = build(kind).eval()
    assert facts_of(model).spec.name == kind
    left, right = images()
    with torch.no_grad():
        out = wrap(model)(left, right, iters=4)
    assert (out.init is None) == (kind == "raft_stereo")
    assert len(out.preds) == len(out.prevs) == len(out.deltas) == 4
    f = out.factor
    assert out.prevs[0].shape == (2, 1, H // f, W // f) and out.preds[0].shape == (2, 1, H, W)
    for k in range(3):  # prevs[k+1] = prevs[k] + deltas[k]
        torch.testing.assert_close(out.prevs[k + 1], out.prevs[k] + out.deltas[k], atol=1e-4, rtol=0)
    # positive-disparity convention: RAFT-Stereo's flow predictions are negated
    raw = model(left, right, iters=4)
    last = -raw[-1] if kind == "raft_stereo" else raw[1][-1]
    torch.testing.assert_close(out.preds[-1], last)


@pytest.mark.parametrize("kind", KINDS)
def test_sru_hook_bounds_deltas_and_remove_restores_bit_for_bit(kind):
    model = build(kind).eval()
    left, right = images(1)
    with torch.no_grad():
        before = wrap(model)(left, right, iters=3)
        handle = attach_sru(model, m=0.5)  # a small m so that the bound bites
        assert isinstance(model.sru, stepreg.StepwiseRegressionUnit)
        assert "sru.conv3.weight" in model.state_dict()
        after = wrap(model)(left, right, iters=3)
        for d in after.deltas:
            assert d.abs().max() <= 1.5 * 0.5 + 1e-6
        assert not torch.allclose(after.preds[-1], before.preds[-1])
        handle.remove()
        assert not hasattr(model, "sru") and "sru.conv3.weight" not in model.state_dict()
        again = wrap(model)(left, right, iters=3)
    for a, b in zip(before.preds, again.preds):
        assert torch.equal(a, b)


def test_sru_after_leaves_first_updates_free_and_recorder_sees_sru_output():
    model = build("igev_stereo").eval()
    left, right = images(2)
    with torch.no_grad():
        free = wrap(model)(left, right, iters=3)
        # recorder registered before the SRU: it must still see the SRU's output
        with UpdateRecorder(model.update_block) as rec:
            handle = attach_sru(model, m=0.25, after=1)
            out = model(left, right, iters=3)
        handle.remove()
    torch.testing.assert_close(rec.deltas[0], free.deltas[0])  # update 1 unconstrained
    assert rec.deltas[1].abs().max() <= 1.5 * 0.25 + 1e-6
    assert len(rec.prevs) == 3 and out[0].shape == (2, 1, H, W)


@pytest.mark.parametrize("kind", KINDS)
def test_adapter_to_stepwise_loss_trains_every_used_parameter(kind):
    model = build(kind).train()
    attach_sru(model, m=M[kind])
    left, right = images(3)
    gt = torch.rand(2, 1, H, W) * 40 + 2
    out = wrap(model)(left, right, iters=3)
    cfg = stepreg.StepwiseConfig.reference(m=M[kind])
    loss = stepreg.stepwise_loss(out.preds, gt, gt > 0, init=out.init, prevs=out.prevs, deltas=out.deltas, config=cfg, return_terms=True)
    loss.total.backward()
    assert torch.isfinite(loss.total)
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.sru.parameters())
    # every parameter the forward pass uses gets a gradient. Like upstream, the
    # tiny RAFT-Stereo (one GRU level) builds coarser context heads it never
    # calls, and IGEV-Stereo's last hourglass deconvolution owns a BatchNorm it
    # never applies (bn=False upstream, but the module exists in the checkpoint).
    unused = ("cnet.layer5", "cnet.outputs32", "update_block.gru32", "cnet.layer4", "cnet.outputs16",
              "update_block.gru16", "context_zqr_convs.1", "context_zqr_convs.2", "cost_agg.conv1_up.bn")
    missing = [n for n, p in model.named_parameters() if p.grad is None and not n.startswith(unused)]
    assert missing == []


def test_feature_channels_match_the_papers_counts():
    assert feature_channels(RAFTStereo(RAFTStereoConfig.sceneflow())) == 4 * 9
    assert feature_channels(IGEVStereo(IGEVStereoConfig.default())) == 162
    with pytest.raises(ValueError, match="update_block"):
        feature_channels(torch.nn.Linear(2, 2))


def test_load_checkpoint_strips_module_prefix_and_maps_sr_stereo_keys(tmp_path):
    src = build("igev_stereo", seed=1)
    attach_sru(src, m=2.0)
    est = EdgeEstimator()
    state = {"module." + k.replace("sru.", "unnet.", 1) if k.startswith("sru.") else "module." + k: v
             for k, v in src.state_dict().items()}
    state.update({"module.edge_estimator." + k: v for k, v in est.state_dict().items()})
    path = tmp_path / "sr_stereo.pth"
    torch.save(state, path)

    dst = build("igev_stereo", seed=2)
    with pytest.raises(ValueError, match="attach the SRU first"):
        load_checkpoint(dst, path)
    attach_sru(dst, m=2.0)
    result = load_checkpoint(dst, path)
    for k, v in src.state_dict().items():
        assert torch.equal(dst.state_dict()[k], v)
    est2 = EdgeEstimator()
    est2.load_state_dict(result.edge_estimator)
    assert torch.equal(est2.conv3.weight, est.conv3.weight)

    # nested training checkpoints and missing keys named in the error
    partial = {k: v for k, v in src.state_dict().items() if not k.startswith("update_block")}
    with pytest.raises(ValueError, match=r"missing key\(s\) \['update_block"):
        load_checkpoint(dst, {"model": partial, "step": 3})
    res = load_checkpoint(dst, {"model": partial}, strict=False)
    assert res.missing and all(k.startswith("update_block") for k in res.missing)
    res = load_checkpoint(dst, partial, allow_missing=("update_block.",))  # strict, but these may be absent
    assert res.missing and all(k.startswith("update_block.") for k in res.missing)
    with pytest.raises(ValueError, match=r"missing key\(s\) \['update_block"):
        load_checkpoint(dst, partial, allow_missing=("cnet.",))


def _snapshot(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _unchanged(model, before):
    after = model.state_dict()
    return after.keys() == before.keys() and all(torch.equal(after[k], v) for k, v in before.items())


def test_failed_load_checkpoint_leaves_the_model_untouched(tmp_path):
    src, dst = build("raft_stereo", seed=1), build("raft_stereo", seed=2)
    good = src.state_dict()
    before = _snapshot(dst)
    last = list(good)[-1]  # the failure comes after most keys would have been copied
    missing = {k: v for k, v in good.items() if k != last}
    unexpected = {**good, "fnet.extra.weight": torch.zeros(3)}
    wrong = {**good, last: torch.zeros(*good[last].shape, 2)}
    torch.save({"model": wrong}, tmp_path / "wrong.pth")
    for state, pattern in [(missing, r"1 missing key\(s\) \[" + repr(last)),
                           (unexpected, r"1 unexpected key\(s\) \['fnet.extra.weight'\]"),
                           (wrong, r"another shape .*" + last.replace(".", r"\.")),
                           (tmp_path / "wrong.pth", r"another shape")]:
        with pytest.raises(ValueError) as info:
            load_checkpoint(dst, state)
        assert _unchanged(dst, before)
        assert re.search(pattern, str(info.value)) and "nothing was loaded" in str(info.value)
    # strict=False tolerates missing / unexpected keys as before, never a wrong shape
    with pytest.raises(ValueError, match=r"\(checkpoint vs model\) \[.*" + re.escape(str(tuple(wrong[last].shape)))):
        load_checkpoint(dst, wrong, strict=False)
    assert _unchanged(dst, before)
    res = load_checkpoint(dst, missing, strict=False)
    assert res.missing == [last] and res.unexpected == []
    assert all(torch.equal(dst.state_dict()[k], v) for k, v in missing.items())
    res = load_checkpoint(dst, unexpected, strict=False)
    assert res.unexpected == ["fnet.extra.weight"] and res.missing == []


def test_load_checkpoint_tolerates_what_load_state_dict_fills(tmp_path):
    # upstream checkpoints from before torch 0.4.1 lack BatchNorm's num_batches_tracked
    src, dst = build("raft_stereo", seed=1), build("raft_stereo", seed=2)
    old = {k: v for k, v in src.state_dict().items() if not k.endswith("num_batches_tracked")}
    assert len(old) < len(src.state_dict())
    res = load_checkpoint(dst, old)
    assert res.missing == [] and all(torch.equal(dst.state_dict()[k], v) for k, v in old.items())


class _Evil:
    def __reduce__(self):
        return (print, ("this must never run",))


class _Shell:
    def __reduce__(self):
        return (os.system, ("echo this must never run",))


def test_load_checkpoint_refuses_pickled_code(tmp_path, capsys):
    path = tmp_path / "evil.pth"
    with open(path, "wb") as f:
        torch.save({"model": _Evil()}, f)
    with pytest.raises(ValueError, match="refusing to load"):
        load_checkpoint(build("raft_stereo"), path)
    assert "must never run" not in capsys.readouterr().out
    with pytest.raises(FileNotFoundError):
        load_checkpoint(build("raft_stereo"), tmp_path / "nope.pth")


def test_read_checkpoint_and_strip_module_prefix(tmp_path):
    from stepreg.adapters.checkpoint import read_checkpoint, strip_module_prefix

    path = tmp_path / "ok.pth"
    torch.save({"model": {"module.a": torch.ones(2)}, "step": 3}, path)
    obj = read_checkpoint(path)
    assert obj["step"] == 3 and torch.equal(obj["model"]["module.a"], torch.ones(2))
    (tmp_path / "junk.pth").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="cannot read estimator .*junk.pth"):
        read_checkpoint(tmp_path / "junk.pth", "estimator")
    with pytest.raises(FileNotFoundError, match="estimator not found"):
        read_checkpoint(tmp_path / "nope.pth", "estimator")
    stripped = strip_module_prefix({"module.module.fnet.w": 1, "module.b": 2, "c.module.d": 3})
    assert stripped == {"fnet.w": 1, "b": 2, "c.module.d": 3}  # leading prefixes only, nested ones too


def test_read_checkpoint_says_why_it_cannot_read_a_file(tmp_path, capfd):
    from stepreg.adapters.checkpoint import read_checkpoint

    evil = tmp_path / "evil.pt"
    torch.save({"model": _Shell()}, evil)
    with pytest.raises(ValueError) as info:
        read_checkpoint(evil)
    text = str(info.value)
    assert "refusing to load" in text and "needs code to unpickle" in text
    assert os.system.__module__ + ".system" in text  # the global it asks for, e.g. posix.system
    assert "weights_only=False" not in text and "weights_only set to False" not in text
    assert "must never run" not in capfd.readouterr().out
    cases = {
        "junk.pt": (b"junk\n", r"junk.pt: not a PyTorch checkpoint \(neither a zip archive nor a legacy pickle"),
        "empty.pt": (b"", r"empty.pt: the file is empty \(0 bytes\)"),
    }
    good = tmp_path / "good.pt"
    torch.save({"a": torch.zeros(100)}, good)
    data = good.read_bytes()
    cases["cut.pt"] = (data[: len(data) // 2], r"cut.pt: truncated zip archive")
    torch.save({"a": torch.zeros(100)}, good, _use_new_zipfile_serialization=False)
    data = good.read_bytes()
    cases["cut_legacy.pt"] = (data[: len(data) // 2], r"cut_legacy.pt: truncated legacy \(pickle\) checkpoint")
    for name, (content, pattern) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ValueError, match=pattern) as info:
            read_checkpoint(tmp_path / name)
        assert "weights_only" not in str(info.value) and "miniz" not in str(info.value)
    assert read_checkpoint(good)["a"].shape == (100,)  # the legacy format still reads


class UpstreamRAFTStereo(torch.nn.Module):
    """Stands in for a model object built from the upstream repository: its own
    class, options in ``self.args`` (an argparse namespace, no
    ``config``), and the upstream attribute names the adapters rely on."""

    def __init__(self):
        super().__init__()
        import argparse

        inner = build("raft_stereo")
        self.args = argparse.Namespace(n_downsample=inner.config.n_downsample, corr_levels=inner.config.corr_levels,
                                       corr_radius=inner.config.corr_radius)
        self.fnet, self.cnet, self.update_block = inner.fnet, inner.cnet, inner.update_block
        self._inner = [inner]  # not registered: parameters are those above

    def forward(self, image1, image2, iters=12, test_mode=False):
        return self._inner[0](image1, image2, iters=iters, test_mode=test_mode)


def test_adapters_work_on_upstream_structured_objects():
    model = UpstreamRAFTStereo().eval()
    assert not hasattr(model, "config") and facts_of(model).spec.name == "raft_stereo"
    left, right = images(4)
    with torch.no_grad():
        out = wrap(model)(left, right, iters=3)
        assert out.factor == 2 ** model.args.n_downsample and len(out.deltas) == 3
        handle = attach_sru(model, m=0.5)
        assert feature_channels(model) == model.args.corr_levels * (2 * model.args.corr_radius + 1)
        bounded = wrap(model)(left, right, iters=3)
        handle.remove()
    assert all(d.abs().max() <= 0.75 + 1e-6 for d in bounded.deltas)
    assert not torch.allclose(bounded.preds[-1], out.preds[-1])


def test_recorded_updates_end_at_the_models_final_low_res_disparity():
    model = build("raft_stereo").eval()
    left, right = images(5)
    with torch.no_grad():
        with UpdateRecorder(model.update_block, negate=True) as rec:
            flow_low, flow_up = model(left, right, iters=4, test_mode=True)
    final = rec.prevs[-1] + rec.deltas[-1]
    torch.testing.assert_close(final, -flow_low[:, :1], atol=1e-4, rtol=0)
    assert torch.all(flow_low[:, 1] == 0)


def test_a_registered_family_reaches_the_loss_presets():
    from stepreg import StepwiseConfig
    from stepreg.adapters import ModelSpec, register_model
    from stepreg.adapters import spec as spec_module
    from stepreg.losses import MODEL_DEFAULTS

    class MyStereoSpec(ModelSpec):
        name = "my_stereo_for_test"
        default_m = 3.0
        max_disp = 400.0

    try:
        with pytest.raises(ValueError, match="register its family"):
            StepwiseConfig.paper("my_stereo_for_test")
        register_model(MyStereoSpec())
        config = StepwiseConfig.paper("my_stereo_for_test")
        assert (config.m, config.max_disp) == (3.0, 400.0)
        assert StepwiseConfig.baseline("my_stereo_for_test").max_disp == 400.0

        class Changed(MyStereoSpec):
            default_m = 4.0

        with pytest.raises(ValueError):  # the name is taken
            register_model(Changed())
        register_model(Changed(), replace=True)
        assert StepwiseConfig.paper("my_stereo_for_test").m == 4.0
    finally:
        spec_module._REGISTRY.pop("my_stereo_for_test", None)
        MODEL_DEFAULTS.pop("my_stereo_for_test", None)
