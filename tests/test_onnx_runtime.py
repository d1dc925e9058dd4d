"""The ConvAE's ONNX twin: same output as PyTorch, picked where it should be, refused where stale."""

import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from controllers.convae.images import render
from controllers.convae.model import ConvAE, ConvAEConfig, load_model, save_model
from controllers.convae.onnx_runtime import HASH_KEY, OnnxConvAE, onnx_path_for, weights_sha256
from controllers.planner import DEFAULT_WEIGHTS, FAST_WEIGHTS, ConvAEPlanner, StaleTwinWarning

ROOT = Path(__file__).resolve().parents[1]


def _torch_fp32(model: ConvAE, images: np.ndarray) -> np.ndarray:
    with torch.inference_mode():
        return model(torch.from_numpy(images)[:, None])[:, 0].clamp(0.0, 1.0).numpy()


@pytest.mark.parametrize("weights", [FAST_WEIGHTS, DEFAULT_WEIGHTS], ids=lambda p: p.name)
def test_shipped_twin_matches_its_weights_and_pytorch(weights):
    model, _ = load_model(weights)
    twin = OnnxConvAE(onnx_path_for(weights), weights_sha256(model))  # raises if stale
    rng = np.random.default_rng(3)
    team = rng.uniform(-50.0, 50.0, (6, 2))
    for size in (128, 256):  # one graph for every image size (dynamic axes)
        images = np.stack([render(team, size), rng.random((size, size), dtype=np.float32)])
        np.testing.assert_allclose(twin(images), _torch_fp32(model, images), atol=2e-5)


def test_fp32_planner_runs_the_twin_and_plans_what_pytorch_plans():
    onnx = ConvAEPlanner.load(FAST_WEIGHTS, precision="fp32")
    eager = ConvAEPlanner.load(FAST_WEIGHTS, precision="fp32", runtime="torch")
    assert (onnx.runtime, eager.runtime) == ("onnx", "torch-fp32")
    assert ConvAEPlanner.load(FAST_WEIGHTS, precision="bf16").runtime == "torch-bf16"
    rng = np.random.default_rng(11)
    for _ in range(8):
        team = rng.uniform(-70.0, 70.0, (int(rng.integers(3, 9)), 2))
        a, b = onnx.plan(team, power_dbm=3.0), eager.plan(team, power_dbm=3.0)
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, atol=1e-3)  # metres


@pytest.fixture
def student(tmp_path):
    """A small model file with a twin of its own (exported from it) beside it."""
    pytest.importorskip("onnx")
    from controllers.convae.onnx_runtime import export_onnx

    torch.manual_seed(0)
    model = ConvAE(ConvAEConfig(width=8))
    save_model(tmp_path / "m.pt", model, {})
    model, _ = load_model(tmp_path / "m.pt")
    export_onnx(model, tmp_path / "m.onnx")
    return tmp_path / "m.pt", model


def test_export_round_trip_on_rectangular_images(student):
    path, model = student
    twin = OnnxConvAE(path.with_suffix(".onnx"), weights_sha256(model))
    images = np.random.default_rng(0).random((3, 128, 192), dtype=np.float32)
    np.testing.assert_allclose(twin(images), _torch_fp32(model, images), atol=2e-5)
    assert ConvAEPlanner.load(path, precision="fp32").runtime == "onnx"


def test_a_stale_twin_is_never_run(student):
    path, model = student
    with torch.no_grad():
        model.decoder[-1].bias += 0.5  # retrained: the twin beside it is now stale
    save_model(path, model, {})
    with pytest.warns(StaleTwinWarning, match="other weights"):
        planner = ConvAEPlanner.load(path, precision="fp32")
    assert planner.runtime == "torch-fp32"
    with pytest.raises(ValueError, match="re-export"):
        ConvAEPlanner.load(path, precision="fp32", runtime="onnx")


def test_corrupt_or_missing_twin_is_a_one_line_error(tmp_path):
    shutil.copy(FAST_WEIGHTS, tmp_path / "m.pt")
    with pytest.raises(ValueError, match="ONNX twin") as err:
        ConvAEPlanner.load(tmp_path / "m.pt", precision="fp32", runtime="onnx")
    assert "\n" not in str(err.value)
    assert ConvAEPlanner.load(tmp_path / "m.pt", precision="fp32").runtime == "torch-fp32"  # no twin: PyTorch
    (tmp_path / "m.onnx").write_bytes(b"\x08\x07not a protobuf" * 40)
    with pytest.raises(ValueError, match="not a readable ONNX model") as err:
        ConvAEPlanner.load(tmp_path / "m.pt", precision="fp32", runtime="onnx")
    assert "\n" not in str(err.value)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert ConvAEPlanner.load(tmp_path / "m.pt", precision="fp32").runtime == "torch-fp32"
    assert any(issubclass(w.category, StaleTwinWarning) for w in seen)
    with pytest.raises(ValueError, match="fp32 only"):
        ConvAEPlanner.load(tmp_path / "m.pt", precision="bf16", runtime="onnx")


def test_export_cli_writes_a_twin_that_records_its_weights(tmp_path):
    pytest.importorskip("onnx")
    import onnx

    shutil.copy(FAST_WEIGHTS, tmp_path / "w.pt")
    run = subprocess.run([sys.executable, "-m", "controllers.convae.onnx_runtime", str(tmp_path / "w.pt")],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "wrote" in run.stdout and "w.onnx" in run.stdout
    meta = {p.key: p.value for p in onnx.load(str(tmp_path / "w.onnx")).metadata_props}
    assert meta[HASH_KEY] == weights_sha256(load_model(tmp_path / "w.pt")[0])
    bad = subprocess.run([sys.executable, "-m", "controllers.convae.onnx_runtime", str(tmp_path / "none.pt")],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "error:" in bad.stderr


def test_patrol_cli_chooses_the_runtime(tmp_path):
    out = ["--out", str(tmp_path)]
    from sim.patrol import InputError, config_from_args, make_planner, patrol_weights

    cfg = config_from_args(["--precision", "fp32", *out])
    assert (cfg.runtime, patrol_weights(cfg)) == ("auto", FAST_WEIGHTS)
    assert make_planner(cfg).runtime == "onnx"
    cfg = config_from_args(["--precision", "fp32", "--runtime", "torch", *out])
    assert make_planner(cfg).runtime == "torch-fp32"
    # ONNX Runtime asked for: the distilled model, whatever the CPU has
    assert patrol_weights(config_from_args(["--runtime", "onnx", *out])) == FAST_WEIGHTS
    with pytest.raises(InputError, match="fp32 only"):
        make_planner(config_from_args(["--precision", "bf16", "--runtime", "onnx", *out]))
