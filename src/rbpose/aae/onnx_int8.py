"""The encoder in int8 on ONNX Runtime (a candidate of the precision probe, docs/algorithm.md §17).

:class:`rbpose.aae.model.EncoderNet` is written as an ONNX graph directly from its weights (``onnx.helper``:
four Conv + Relu, the fully connected head, L2 normalisation; no exporter, so no onnxscript dependency). Its
convolutions (over 95 % of the fast profile's MACs) are quantised by ONNX Runtime's static post-training
quantisation: QDQ, per-tensor int8 weights (per-channel measured 1.1–1.7× slower), uint8 activations, min-max
ranges calibrated on crops of the object itself (renders over smooth random backgrounds,
:func:`calibration_crops`). The head and the normalisation stay fp32 in the same graph: one call per batch (a
torch head after it measured 25 % slower, the two thread pools contending). ONNX Runtime's kernels are
batch-invariant (tested bit for bit), so the scorer encodes a request in one call
(``Int8Encoder.batch_invariant``).

Measured: ``benchmarks/RESULTS.md`` (Session 9); on the AMD EPYC with AVX-512 VNNI about 1.5× bf16 and 3× fp32
at a batch of 100, codes agreeing with fp32's to a median cosine of 0.9998.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import torch

from rbpose.aae.model import Encoder, EncoderNet, _crops_to_tensor

__all__ = ["available", "conv_graph", "quantise", "Int8Encoder", "calibration_crops", "PRECISION"]

PRECISION = "int8"
"""The name of this candidate in the probe, the cache and ``$RBPOSE_DTYPE``."""


def available() -> str | None:
    """None when ONNX Runtime and onnx import; else why not (one line)."""
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError as exc:  # an install without them still runs, in torch
        return f"onnxruntime / onnx not importable ({exc})"
    return None


def conv_graph(net: EncoderNet) -> bytes:
    """Serialised ONNX model of the whole encoder: crops (B, S, S, 3) uint8 RGB → ``codes`` (B, D) float32 unit
    rows and ``features`` (B, F) float32, exactly ``torch.flatten(net.conv(crops / 255), 1)`` (channels
    first inside) and its normalised fully connected head."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    s = net.profile.input_size
    nodes = [helper.make_node("Transpose", ["crops"], ["nhwc_f"], perm=[0, 3, 1, 2]),
             helper.make_node("Cast", ["nhwc_f"], ["x_f"], to=TensorProto.FLOAT),
             helper.make_node("Mul", ["x_f", "inv255"], ["h0"])]
    inits = [numpy_helper.from_array(np.array(1.0 / 255.0, np.float32), "inv255")]
    h = "h0"
    convs = [m for m in net.conv if isinstance(m, torch.nn.Conv2d)]
    for i, conv in enumerate(convs):
        w = conv.weight.detach().float().contiguous().numpy()
        b = conv.bias.detach().float().contiguous().numpy()
        inits += [numpy_helper.from_array(w, f"w{i}"), numpy_helper.from_array(b, f"b{i}")]
        k = int(w.shape[-1])
        nodes += [helper.make_node("Conv", [h, f"w{i}", f"b{i}"], [f"c{i}"], strides=list(conv.stride),
                                   pads=[conv.padding[0], conv.padding[1]] * 2, kernel_shape=[k, k]),
                  helper.make_node("Relu", [f"c{i}"], [f"r{i}"])]
        h = f"r{i}"
    nodes.append(helper.make_node("Flatten", [h], ["features"], axis=1))
    inits += [numpy_helper.from_array(net.fc.weight.detach().float().numpy().T.copy(), "fc_w"),
              numpy_helper.from_array(net.fc.bias.detach().float().numpy().copy(), "fc_b")]
    nodes += [helper.make_node("Gemm", ["features", "fc_w", "fc_b"], ["z"], name="head_fc"),
              helper.make_node("LpNormalization", ["z"], ["codes"], axis=1, p=2, name="head_normalise")]
    side = s // 16
    graph = helper.make_graph(
        nodes, "rbpose_encoder",
        [helper.make_tensor_value_info("crops", TensorProto.UINT8, ["batch", s, s, 3])],
        [helper.make_tensor_value_info("codes", TensorProto.FLOAT, ["batch", net.profile.code_dim]),
         helper.make_tensor_value_info("features", TensorProto.FLOAT,
                                       ["batch", net.profile.filters[-1] * side * side])],
        inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    return model.SerializeToString()


def quantise(net: EncoderNet, crops: np.ndarray) -> bytes:
    """The int8 model (serialised ONNX) of ``net``'s convolutions, calibrated on ``crops`` (N, S, S, 3) uint8."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._batches = iter([{"crops": crops[i:i + 16]} for i in range(0, len(crops), 16)])

        def get_next(self):
            return next(self._batches, None)

    with tempfile.TemporaryDirectory(prefix="rbpose-int8-") as tmp:
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        src.write_bytes(conv_graph(net))
        quantize_static(str(src), str(dst), Reader(), quant_format=QuantFormat.QDQ, per_channel=False,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        op_types_to_quantize=["Conv"])  # the head stays fp32
        return dst.read_bytes()


class Int8Encoder(Encoder):
    """An :class:`Encoder` whose convolutions run in int8 on ONNX Runtime (``model``: :func:`quantise`'s bytes);
    the head runs in fp32 in the same graph. ``dtype`` is float32 (the head's and the features'); ``precision``
    says int8."""

    def __init__(self, net: EncoderNet, model: bytes, sha256: str = "", reason: str = "",
                 threads: int | None = None) -> None:
        import onnxruntime as ort

        super().__init__(net, torch.device("cpu"), torch.float32, sha256, reason)
        options = ort.SessionOptions()
        options.intra_op_num_threads = int(threads or torch.get_num_threads())
        options.inter_op_num_threads = 1
        # no spin-waiting between calls: the torch head runs on the same cores right after
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self._session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
        self.model_bytes = model

    @property
    def precision(self) -> str:
        return PRECISION

    batch_invariant = True
    """A row's code does not depend on the batch it is encoded in (ONNX Runtime's kernels: tested bit for bit),
    so the scorer encodes a request in one call."""

    def _run(self, output: str, crops: np.ndarray | torch.Tensor, width: int) -> torch.Tensor:
        t = _crops_to_tensor(crops, self.input_size)
        if t.shape[0] == 0:
            return torch.zeros((0, width), dtype=torch.float32)
        (out,) = self._session.run([output], {"crops": np.ascontiguousarray(t.cpu().numpy())})
        return torch.from_numpy(out)

    def encode(self, crops: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Codes (B, D) float32 unit rows of crops (B, S, S, 3) uint8, all in one ONNX Runtime call."""
        return self._run("codes", crops, self.code_dim)

    def features(self, crops: np.ndarray | torch.Tensor) -> torch.Tensor:
        side = self.input_size // 16
        return self._run("features", crops, self.profile.filters[-1] * side * side)


def calibration_crops(folder: str | os.PathLike, size: int, n_views: int = 48, n_plain: int = 16,
                      seed: int = 0) -> np.ndarray:
    """Crops (n_views + n_plain, S, S, 3) uint8: the model folder's object rendered at random rotations over
    smooth random backgrounds, and backgrounds alone (what a tracker's RoIs hold). Backgrounds only when the
    object's mesh cannot be opened (assets not fetched)."""
    import logging

    from rbpose.aae.model import read_model_json
    from rbpose.aae.model_folder import geometry_from_meta
    from rbpose.aae.precision import smooth_crops
    from rbpose.aae.target_object import object_from_meta
    from rbpose.aae.views import ViewRenderer
    from rbpose.common.geometry import random_rotations

    backgrounds = smooth_crops(size, n_views + n_plain, seed=seed).numpy()
    try:
        meta = read_model_json(folder)
        vr = ViewRenderer(object_from_meta(meta["object"]).render_mesh, geometry_from_meta(meta))
        try:
            views = vr.render_many(random_rotations(n_views, np.random.default_rng(seed)))
        finally:
            vr.close()
    except Exception as exc:  # noqa: BLE001 - no mesh, no EGL: calibrate on backgrounds (a coarser range)
        logging.getLogger("rbpose.precision").warning("int8 calibration without renders of %s: %s", folder, exc)
        return backgrounds
    alpha = views[..., 3:4].astype(np.float32) / 255.0
    over = views[..., :3] * alpha + backgrounds[:n_views] * (1.0 - alpha)
    return np.concatenate([over.round().clip(0, 255).astype(np.uint8), backgrounds[n_views:]])
