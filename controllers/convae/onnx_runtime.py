"""The ConvAE on ONNX Runtime: the fp32 inference path for CPUs without bf16 matrix units.

A ConvAE file `W.pt` may have an exported twin `W.onnx` beside it (`python -m
controllers.convae.onnx_runtime W.pt` writes it; the shipped models come with theirs). The
twin records the SHA-256 of the weights it was exported from, so a retrained `W.pt` never
runs with a stale graph. Why: on one CPU thread ONNX Runtime's fused convolutions run the
distilled model 1.6-2.4x faster than PyTorch eager in fp32, with the same output to 1e-6
(docs/DESIGN.md, "Performance notes"). Exporting needs the `onnx` package (the `dev` extra);
running needs only `onnxruntime`.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import sys
import warnings
from pathlib import Path

import numpy as np

HASH_KEY = "relaynet_weights_sha256"
OPSET = 17


def weights_sha256(model: "object") -> str:
    """SHA-256 over a ConvAE's architecture and fp32 weights (what its output depends on)."""
    import json
    from dataclasses import asdict

    import torch

    h = hashlib.sha256(json.dumps(asdict(model.cfg), sort_keys=True).encode())
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().to(torch.float32).cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def onnx_path_for(weights: Path) -> Path:
    """Where the exported twin of `weights` lives: beside it, suffix `.onnx`."""
    return Path(weights).with_suffix(".onnx")


def export_onnx(model: "object", path: Path) -> Path:
    """Write `model` (a ConvAE, eval mode) as ONNX with dynamic batch and image size; atomic."""
    import torch

    try:
        import onnx
    except ImportError as exc:
        raise RuntimeError("exporting to ONNX needs the 'onnx' package: pip install onnx "
                           "(or the project's dev extra)") from exc
    model = model.eval()
    x = torch.zeros(1, 1, 128, 128)
    buf = io.BytesIO()
    axes = {0: "batch", 2: "height", 3: "width"}
    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated for the torch.export one, which needs onnxscript
        # and gave a slower graph for this net (docs/DESIGN.md, "Performance notes").
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(model, (x,), buf, input_names=["image"], output_names=["relays"], dynamo=False,
                          opset_version=OPSET, dynamic_axes={"image": axes, "relays": axes})
    proto = onnx.load_from_string(buf.getvalue())
    entry = proto.metadata_props.add()
    entry.key, entry.value = HASH_KEY, weights_sha256(model)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(proto.SerializeToString())
    tmp.replace(path)
    return path


class OnnxConvAE:
    """An ONNX Runtime session for a ConvAE twin: images `(B, S, S)` -> relay images `(B, S, S)`."""

    def __init__(self, path: Path, expected_sha256: str | None = None, threads: int = 1) -> None:
        """Open `path`; raise a one-line ValueError if it is unreadable or was exported from
        other weights than `expected_sha256`, ImportError if onnxruntime is missing."""
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(1, int(threads))
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3  # errors only: a CPU without a GPU is not worth a warning
        try:
            self._session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 (ORT raises its own exception types for every kind of bad file)
            raise ValueError(f"{path}: not a readable ONNX model ({type(exc).__name__}); re-export it with "
                             f"`python -m controllers.convae.onnx_runtime WEIGHTS.pt`") from None
        found = self._session.get_modelmeta().custom_metadata_map.get(HASH_KEY)
        if expected_sha256 is not None and found != expected_sha256:
            raise ValueError(f"{path} was exported from other weights than its .pt; re-export it with "
                             f"`python -m controllers.convae.onnx_runtime WEIGHTS.pt`")
        self.path = Path(path)
        self._input = self._session.get_inputs()[0].name

    def __call__(self, images: np.ndarray) -> np.ndarray:
        """Relay images `(B, S, S)` float32 in [0, 1] for task images `(B, S, S)`."""
        x = np.ascontiguousarray(images, np.float32)[:, None]
        y = self._session.run(None, {self._input: x})[0][:, 0]
        return np.clip(y, 0.0, 1.0, out=y)


def main(argv: list[str] | None = None) -> int:
    """`python -m controllers.convae.onnx_runtime W.pt [...]`: write each W.onnx and check it."""
    ap = argparse.ArgumentParser(prog="python -m controllers.convae.onnx_runtime",
                                 description="Export ConvAE weights to ONNX (W.pt -> W.onnx beside it) "
                                             "and check the twin against PyTorch on random images.")
    ap.add_argument("weights", nargs="+", type=Path, help="ConvAE .pt files")
    args = ap.parse_args(argv)
    import torch

    from controllers.convae.model import load_model

    for w in args.weights:
        try:
            model, _ = load_model(w)
            out = export_onnx(model, onnx_path_for(w))
            twin = OnnxConvAE(out, weights_sha256(model))
        except (OSError, ValueError, RuntimeError) as exc:
            print(f"error: {w}: {exc}", file=sys.stderr)
            return 2
        rng = np.random.default_rng(0)
        worst = 0.0
        for size in (128, 192, 256):
            x = rng.random((2, size, size), dtype=np.float32)
            with torch.inference_mode():
                ref = model(torch.from_numpy(x)[:, None])[:, 0].clamp(0.0, 1.0).numpy()
            worst = max(worst, float(np.abs(twin(x) - ref).max()))
        print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB); largest difference from PyTorch on "
              f"128-256 px random images: {worst:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
