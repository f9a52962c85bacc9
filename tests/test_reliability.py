"""Bad inputs, damaged files, full and read-only disks, concurrent runs: every program
fails with one line (exit 2) naming the flag or file and the fix, never silently and
never with a traceback; every output is complete or absent; a run holds its folder.

Programs are called in-process (their ``main`` returns the exit code) unless the case
needs a separate process (another interpreter's stdout encoding, a missing package).
Full and read-only disks are small tmpfs mounts (root only; skipped elsewhere).
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

from stepreg import engine
from stepreg.engine.outputs import describe_os_error
from stepreg.adapters.raft_stereo import RAFTStereo, RAFTStereoConfig
from stepreg.data import SyntheticStereo, read_pfm, write_image, write_kitti_disp
from stepreg.data.io import atomic_write

from test_programs import EXAMPLES, ENV, ROOT, TINY, call, program

torch.set_num_threads(1)


# --------------------------------------------------------------------------- helpers
def tiny_checkpoint(path: Path, **config) -> Path:
    """A stepreg checkpoint of a random tiny RAFT-Stereo with a run config."""
    model = RAFTStereo(RAFTStereoConfig.tiny())
    engine.state.save_checkpoint(path, model=model.state_dict(), step=0,
                           config={"model": "raft_stereo", "config": "tiny", "objective": "ros_dcb", **config})
    return path


def pairs_folder(folder: Path, names, size=(32, 48)) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    s = SyntheticStereo.target_domain(1, size=size, seed=0)[0]
    for name in names:
        left, right = (folder / "L" / name, folder / "R" / name)
        for p, img in ((left, s["left"]), (right, s["right"])):
            p.parent.mkdir(parents=True, exist_ok=True)
            write_image(p, img.permute(1, 2, 0).numpy())
    return folder


def predict_args(ckpt: Path, folder: Path, out: Path, *extra: str):
    return ["--checkpoint", str(ckpt), "--left", str(folder / "L" / "*"), "--right", str(folder / "R" / "*"),
            "--valid-iters", "1", "--width", "native", "--out", str(out), *extra]


@contextlib.contextmanager
def tmpfs(path: Path, size: str = "64k", readonly: bool = False):
    """A small tmpfs at ``path`` (root only), optionally read-only."""
    path.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (",ro" if readonly else "")
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def one_error_line(err: str, *needles: str) -> None:
    """stderr holds an ``error:`` line with every needle, and no traceback."""
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert lines, err
    assert all(n in lines[-1] for n in needles), (needles, lines[-1])


def finished_files(folder: Path):
    """Files under their final names (no hidden temporaries, no lock file)."""
    return sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))


# --------------------------------------------------------------------------- atomic writes
def test_atomic_write_keeps_the_old_file_on_a_failed_write_and_leaves_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "metrics.json"
    atomic_write(target, "old\n")
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~_umask()

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError) as info:
        atomic_write(target, "new\n" * 1000)
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(target)
    assert target.read_text() == "old\n" and os.listdir(tmp_path) == ["metrics.json"]
    line = describe_os_error(info.value)
    assert str(target) in line and "free some space" in line and "--out" in line


def test_atomic_write_streams_a_writer_and_names_the_file_when_the_disk_fills(tmp_path, monkeypatch):
    import tracemalloc

    target, weights = tmp_path / "checkpoint.pt", torch.arange(4_000_000, dtype=torch.float32)  # 16 MB
    tracemalloc.start()
    try:
        atomic_write(target, lambda f: torch.save({"w": weights}, f))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4_000_000 < target.stat().st_size  # not buffered in memory first
    assert torch.equal(torch.load(target)["w"], weights)
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")
    real = tempfile.mkstemp

    def full_disk(*args, **kwargs):  # the temporary is created as usual, its writes fail with ENOSPC
        fd, name = real(*args, **kwargs)
        os.close(fd)
        return os.open("/dev/full", os.O_WRONLY), name

    monkeypatch.setattr(tempfile, "mkstemp", full_disk)
    open_fds = len(os.listdir("/proc/self/fd"))
    for writer in (lambda f: torch.save({"w": weights}, f), lambda f: np.save(f, weights.numpy()), b"x" * 100_000):
        with pytest.raises(OSError) as info:  # torch.save itself reports it as a RuntimeError
            atomic_write(target, writer)
        assert info.value.errno == errno.ENOSPC and info.value.filename == str(target)
    assert len(os.listdir("/proc/self/fd")) == open_fds  # the failed files were closed
    assert os.listdir(tmp_path) == ["checkpoint.pt"] and torch.equal(torch.load(target)["w"], weights)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_checkpoints_get_the_usual_permissions(tmp_path):
    path = engine.state.save_checkpoint(tmp_path / "checkpoint.pt", model={"w": torch.zeros(2)})
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~_umask()


def test_append_log_gains_whole_lines_only(tmp_path, monkeypatch):
    log = engine.outputs.AppendLog(tmp_path / "log.jsonl")
    log.write({"step": 1})
    real = os.write

    def half(fd, data):  # the disk fills up in the middle of the line
        real(fd, data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "write", half)
    with pytest.raises(OSError):
        log.write({"step": 2, "loss": 0.5})
    monkeypatch.setattr(os, "write", real)
    log.write({"step": 3})
    log.close()
    assert [json.loads(x)["step"] for x in (tmp_path / "log.jsonl").read_text().splitlines()] == [1, 3]


def test_taking_a_folder_removes_stale_temporaries_but_nothing_else(tmp_path):
    (tmp_path / ".checkpoint.pt.stepreg-abcd1234.tmp").write_bytes(b"torn")
    (tmp_path / ".hidden.tmp").write_bytes(b"not ours")  # no random part: not a temporary of atomic_write
    (tmp_path / "model.pt").write_bytes(b"keep")
    with engine.outputs.OutputFolder(tmp_path) as held:
        assert held.stale_removed == 1
    assert sorted(os.listdir(tmp_path)) == [".hidden.tmp", "model.pt"]


# --------------------------------------------------------------------------- a run holds its folder
def test_a_second_run_on_a_held_folder_is_refused_naming_the_holder(tmp_path, capsys):
    out = tmp_path / "run"
    with engine.outputs.OutputFolder(out):
        code = call("train", *TINY, "--steps", "2", "--batch-size", "2", "--out", str(out))
        assert code == 2
        one_error_line(capsys.readouterr().err, f"--out {out}", "in use by another run", f"pid {os.getpid()}")
        assert finished_files(out) == []  # nothing written by the refused run
        ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
        folder = pairs_folder(tmp_path / "pairs", ["a.png"])
        assert call("predict", *predict_args(ckpt, folder, out)) == 2
        assert call("evaluate", "--checkpoint", str(ckpt), "--dataset", "synthetic", "--num-samples", "1",
                    "--valid-iters", "1", "--size", "32", "64", "--out", str(out)) == 2
        assert "in use by another run" in capsys.readouterr().err
    assert call("predict", *predict_args(ckpt, folder, out)) == 0  # released: the folder is free again
    assert not (out / ".stepreg.lock").exists()


def test_two_train_processes_on_one_folder_one_is_refused(tmp_path):
    out = tmp_path / "run"
    args = [sys.executable, str(EXAMPLES / "train.py"), *TINY, "--steps", "40", "--batch-size", "2", "--out", str(out)]
    first = subprocess.Popen(args, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(600):  # until the first run holds the folder
            if (out / ".stepreg.lock").exists() and (out / ".stepreg.lock").stat().st_size:
                break
            if first.poll() is not None:
                break
            __import__("time").sleep(0.05)
        second = subprocess.run(args, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)
    finally:
        out_first, err_first = first.communicate(timeout=300)
    assert first.returncode == 0, err_first
    assert second.returncode == 2
    one_error_line(second.stderr, "in use by another run", f"pid {first.pid}")
    steps = [json.loads(x)["step"] for x in (out / "log.jsonl").read_text().splitlines() if '"lr"' in x]
    assert steps == list(range(1, 41))  # one run's log, not two interleaved


# --------------------------------------------------------------------------- output folder errors
def test_out_that_is_a_file_is_refused(tmp_path, capsys):
    out = tmp_path / "file"
    out.write_text("x")
    assert call("train", *TINY, "--steps", "2", "--batch-size", "2", "--out", str(out)) == 2
    one_error_line(capsys.readouterr().err, f"--out {out}", "is a file")
    assert call("evaluate", "--dataset", "synthetic", "--num-samples", "1", "--valid-iters", "1",
                "--size", "32", "64", "--out", str(out)) == 2
    one_error_line(capsys.readouterr().err, f"--out {out}", "is a file")


def test_read_only_out_is_refused_with_one_line(tmp_path, capsys):
    with tmpfs(tmp_path / "ro", readonly=True) as ro:
        for prog, args in (("train", [*TINY, "--steps", "2", "--batch-size", "2"]),
                           ("evaluate", ["--dataset", "synthetic", "--num-samples", "1", "--valid-iters", "1",
                                         "--size", "32", "64"])):
            assert call(prog, *args, "--out", str(ro / "run")) == 2
            one_error_line(capsys.readouterr().err, f"--out {ro / 'run'}", "writable")


def test_full_disk_during_training_is_one_line_and_the_last_checkpoint_survives(tmp_path, capsys):
    # this run's checkpoints are ~3.1 MB with the optimizer: a 5 MB disk holds one, not a second beside it
    with tmpfs(tmp_path / "disk", size="5m") as disk:
        out = disk / "run"
        code = call("train", *TINY, "--steps", "6", "--batch-size", "2", "--ckpt-every", "2", "--out", str(out))
        err = capsys.readouterr().err
        assert code == 2
        one_error_line(err, "No space left on device", "free some space")
        saved = engine.state.load_training_checkpoint(out / "checkpoint.pt")  # complete, loadable
        assert saved["step"] == 2
        assert not [p for p in os.listdir(out) if p.endswith(".tmp")]


def test_full_disk_during_predict_leaves_no_truncated_file(tmp_path, capsys):
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    folder = pairs_folder(tmp_path / "pairs", [f"p{i}.png" for i in range(3)], size=(64, 96))
    with tmpfs(tmp_path / "disk", size="40k") as disk:
        code = call("predict", *predict_args(ckpt, folder, disk / "out", "--format", "pfm"))
        err = capsys.readouterr().err
        assert code == 2
        one_error_line(err, "No space left on device")
        for name in finished_files(disk / "out"):  # what is there under a final name is whole
            if name.endswith(".pfm"):
                assert read_pfm(disk / "out" / name).shape == (64, 96)
        assert not [p for p in os.listdir(disk / "out") if p.endswith(".tmp")]


# --------------------------------------------------------------------------- predict
def test_predict_outputs_are_unique_when_stems_repeat(tmp_path, capsys):
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    folder = pairs_folder(tmp_path / "pairs", ["scene.png", "scene.bmp"])
    out = tmp_path / "out"
    assert call("predict", *predict_args(ckpt, folder, out)) == 0
    assert finished_files(out) == ["scene_bmp_color.png", "scene_bmp_disp.npy", "scene_png_color.png",
                                   "scene_png_disp.npy"]
    capsys.readouterr()


def test_predict_refuses_a_checkpoint_with_non_finite_weights(tmp_path, capsys):
    model = RAFTStereo(RAFTStereoConfig.tiny())
    state = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v for k, v in model.state_dict().items()}
    ckpt = tmp_path / "nan.pt"
    engine.state.save_checkpoint(ckpt, model=state, config={"model": "raft_stereo", "config": "tiny"})
    folder = pairs_folder(tmp_path / "pairs", ["a.png"])
    out = tmp_path / "out"
    assert call("predict", *predict_args(ckpt, folder, out)) == 2
    one_error_line(capsys.readouterr().err, str(ckpt), "non-finite")
    assert not out.exists() or finished_files(out) == []
    assert call("evaluate", "--checkpoint", str(ckpt), "--dataset", "synthetic", "--num-samples", "1",
                "--valid-iters", "1", "--out", str(tmp_path / "eval")) == 2
    one_error_line(capsys.readouterr().err, "non-finite")


def test_predict_writes_nothing_for_a_pair_whose_disparity_is_not_finite(tmp_path, capsys, monkeypatch):
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    folder = pairs_folder(tmp_path / "pairs", ["a.png", "b.png"])
    prog = program("predict")
    real, calls = prog.predict, []

    def nan_first(*args, **kwargs):  # the first pair's disparity comes back NaN
        calls.append(1)
        out = real(*args, **kwargs)
        return out * float("nan") if len(calls) == 1 else out

    monkeypatch.setattr(prog, "predict", nan_first)
    out = tmp_path / "out"
    assert prog.main(predict_args(ckpt, folder, out)) == 1
    assert "NaN or infinite" in capsys.readouterr().err
    assert finished_files(out) == ["b_color.png", "b_disp.npy"]


def test_damaged_saved_config_is_one_line_naming_the_field(tmp_path, capsys):
    ckpt = tiny_checkpoint(tmp_path / "wide.pt", scene_width="wide")
    folder = pairs_folder(tmp_path / "pairs", ["a.png"])
    assert call("predict", *predict_args(ckpt, folder, tmp_path / "out")) == 2
    one_error_line(capsys.readouterr().err, str(ckpt), "scene_width", "'wide'")
    for field, value in (("crop", [64, "x"]), ("m", -1), ("seed", 1.5), ("model", 3)):
        bad = tiny_checkpoint(tmp_path / f"{field}.pt", **{field: value})
        assert call("evaluate", "--checkpoint", str(bad), "--dataset", "synthetic", "--num-samples", "1",
                    "--valid-iters", "1", "--out", str(tmp_path / "eval")) == 2
        one_error_line(capsys.readouterr().err, field)


def test_file_names_that_are_not_utf8_do_not_stop_the_run(tmp_path):
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    folder = pairs_folder(tmp_path / "pairs", [os.fsdecode(b"\xff\xfeodd.png"), "b.png"])
    out = tmp_path / "out"
    env = {**ENV, "PYTHONIOENCODING": "utf-8:strict", "LC_ALL": "C.UTF-8"}
    proc = subprocess.run([sys.executable, str(EXAMPLES / "predict.py"), *predict_args(ckpt, folder, out)],
                          cwd=ROOT, env=env, capture_output=True, timeout=300)
    assert proc.returncode == 0, proc.stderr.decode(errors="replace")
    assert b"Traceback" not in proc.stderr
    assert len([p for p in os.listdir(out) if p.endswith("_disp.npy")]) == 2


# --------------------------------------------------------------------------- evaluate
def test_evaluate_refuses_a_dataset_without_valid_ground_truth(tmp_path, capsys):
    root = tmp_path / "kitti"
    s = SyntheticStereo.target_domain(1, size=(32, 64), seed=0)[0]
    for sub in ("image_2", "image_3", "disp_occ_0"):
        (root / "training" / sub).mkdir(parents=True)
    for i in range(2):
        name = f"{i:06d}_10.png"
        write_image(root / "training" / "image_2" / name, s["left"].permute(1, 2, 0).numpy())
        write_image(root / "training" / "image_3" / name, s["right"].permute(1, 2, 0).numpy())
        write_kitti_disp(root / "training" / "disp_occ_0" / name, np.zeros((32, 64), np.float32))
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    out = tmp_path / "eval"
    assert call("evaluate", "--checkpoint", str(ckpt), "--dataset", "kitti2015", "--root", str(root),
                "--valid-iters", "1", "--out", str(out)) == 2
    one_error_line(capsys.readouterr().err, "kitti2015", str(root), "valid ground-truth pixel")
    assert not (out / "metrics.json").exists()


# --------------------------------------------------------------------------- train --resume
@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("short")
    assert call("train", *TINY, "--steps", "2", "--batch-size", "2", "--ckpt-every", "1", "--out", str(out)) == 0
    return out


def test_resume_without_checkpoint_or_config_is_refused(tmp_path, capsys):
    out = tmp_path / "empty"
    assert call("train", "--out", str(out), "--resume") == 2
    one_error_line(capsys.readouterr().err, "--resume", "no checkpoint.pt and no config.json", "without --resume")
    assert finished_files(out) == []  # no config.json of a default model written


def test_resume_without_checkpoint_takes_the_settings_of_config_json(short_run, tmp_path, capsys):
    out = tmp_path / "killed_early"
    out.mkdir()
    saved = json.loads((short_run / "config.json").read_text())
    (out / "config.json").write_text(json.dumps({**saved, "out": str(out), "steps": 1}))
    assert call("train", "--out", str(out), "--resume") == 0
    config = json.loads((out / "config.json").read_text())
    assert (config["model"], config["config"], config["crop"]) == ("raft_stereo", "tiny", [32, 64])
    assert "holds no checkpoint yet" in capsys.readouterr().out


@pytest.mark.parametrize("damage", ["no_model", "no_optimizer", "other_groups", "wrong_shape", "bad_config"])
def test_resume_from_a_damaged_checkpoint_is_one_line(short_run, tmp_path, capsys, damage):
    out = tmp_path / "run"
    out.mkdir()
    ckpt = torch.load(short_run / "checkpoint.pt", weights_only=True)
    if damage == "no_model":
        del ckpt["model"]
    elif damage == "no_optimizer":
        del ckpt["optimizer"]
    elif damage == "other_groups":
        ckpt["optimizer"]["param_groups"][0]["params"] = ckpt["optimizer"]["param_groups"][0]["params"][:-3]
    elif damage == "wrong_shape":
        key = sorted(ckpt["model"])[len(ckpt["model"]) // 2]
        ckpt["model"][key] = torch.zeros(3, 1, 1)
    else:
        ckpt["config"]["lr"] = "fast"
    torch.save(ckpt, out / "checkpoint.pt")
    assert call("train", "--out", str(out), "--resume") == 2
    one_error_line(capsys.readouterr().err, "--resume", str(out / "checkpoint.pt"))


def _training_objects():
    model, objective = engine.models.prepare_model("raft_stereo", "tiny", "ros_dcb")
    optimizer, scheduler = engine.recipe.build_optimizer(model.parameters(), 1e-3, 10)
    return model, optimizer, scheduler, engine.recipe.make_scaler("cpu", "off")


def test_restore_training_state_is_all_or_nothing(short_run):
    ckpt = torch.load(short_run / "checkpoint.pt", weights_only=True)
    model, optimizer, scheduler, scaler = _training_objects()
    digest = engine.state.parameter_digest(model)
    rng = torch.get_rng_state()
    keys = sorted(ckpt["model"])
    for damage in ("late_key", "optimizer_state_shape", "groups", "missing_key", "step"):
        bad = {**ckpt, "model": dict(ckpt["model"]), "optimizer": json.loads(json.dumps(
            {"param_groups": ckpt["optimizer"]["param_groups"]})) | {"state": dict(ckpt["optimizer"]["state"])}}
        if damage == "late_key":  # a tensor near the end: most others would already be overwritten
            bad["model"][keys[-2]] = torch.zeros(7)
        elif damage == "optimizer_state_shape":
            pid = next(iter(bad["optimizer"]["state"]))
            bad["optimizer"]["state"][pid] = {**bad["optimizer"]["state"][pid], "exp_avg": torch.zeros(5, 5)}
        elif damage == "groups":
            bad["optimizer"]["param_groups"][0]["params"] = bad["optimizer"]["param_groups"][0]["params"][1:]
        elif damage == "missing_key":
            del bad["model"][keys[0]]
        else:
            bad["step"] = "ten"
        with pytest.raises(ValueError):
            engine.state.restore_training_state(bad, model=model, optimizer=optimizer, scheduler=scheduler, scaler=scaler)
        assert engine.state.parameter_digest(model) == digest, damage
        assert optimizer.state_dict()["state"] == {}, damage
        assert torch.equal(torch.get_rng_state(), rng), damage
    assert engine.state.restore_training_state(ckpt, model=model, optimizer=optimizer, scheduler=scheduler,
                                         scaler=scaler) == 2
    assert engine.state.parameter_digest(model) != digest


def test_train_without_scikit_image_says_so_before_training(tmp_path):
    fake = tmp_path / "site"
    (fake / "skimage").mkdir(parents=True)
    (fake / "skimage" / "__init__.py").write_text("raise ImportError('No module named skimage')\n")
    env = {**ENV, "PYTHONPATH": os.pathsep.join([str(fake), ENV.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, str(EXAMPLES / "train.py"), *TINY, "--steps", "2", "--batch-size", "2",
                           "--num-workers", "1", "--out", str(tmp_path / "run")],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    one_error_line(proc.stderr, "scikit-image")
    assert "step " not in proc.stdout


# --------------------------------------------------------------------------- dape.py --restore
def test_dape_restore_with_an_estimator_that_does_not_fit_is_one_line(tmp_path, capsys):
    from stepreg.dape import EdgeEstimator

    est = EdgeEstimator().state_dict()
    key = next(k for k, v in est.items() if v.dim() == 4)
    est[key] = torch.zeros(2, 2, 3, 3)
    ckpt = tmp_path / "bad_estimator.pt"
    engine.state.save_checkpoint(ckpt, model=RAFTStereo(RAFTStereoConfig.tiny()).state_dict(), edge_estimator=est,
                           config={"model": "raft_stereo", "config": "tiny"})
    assert call("dape", "--restore", str(ckpt), "--out", str(tmp_path / "dape")) == 2
    one_error_line(capsys.readouterr().err, f"--restore {ckpt}", "EdgeEstimator")
