"""ONNX graphs of the two networks, built from OUR converted params (no torch, no tracing).

The graphs are written node by node with ``onnx.helper`` and mirror the Flax modules exactly
(``jaxface.models.retinaface`` and ``jaxface.models.mobilefacenet``): BatchNorm is already folded into every
convolution by the converter, so each layer is one ``Conv`` with a bias followed by its activation. Kernels go from
Flax HWIO to ONNX OIHW; a depthwise kernel (kh, kw, 1, C) becomes (C, 1, kh, kw) with ``group = C``.

* :func:`retinaface_graph` ``(params, config)``: input ``frames`` (N, H, W, 3) uint8 BGR (any N, H, W) and, with
  ``border_exact`` (the default), ``image_hw`` (N, 2) int32, each frame's real size in the top-left corner of its
  canvas. Outputs the raw heads ``loc`` (N, P, 4), ``conf`` (N, P, 2, after softmax) and ``landms`` (N, P, 10) in
  the prior order of :func:`jaxface.models.retinaface.prior_boxes`. Mean subtraction, the border masking
  (``jaxface.ops.conv.zero_outside`` before every convolution wider than 1x1) and torch's nearest upsampling rule
  (source index floor(dst * in / out) in float32) are in the graph, so decoding, top-k, NMS and SORT stay the JAX
  code of ``jaxface.detector``.
* :func:`mobilefacenet_graph` ``(params, config)``: input ``crops`` (N, h, w, 3) float32 BGR 0-255 (the aligned
  crops of ``jaxface.ops.align.align_faces``); output ``embedding`` (N, D), the raw (not normalised) embedding, as
  ``MobileFaceNet.__call__`` returns it. The variant's normalisation is in the graph and the BGR -> RGB flip is
  folded into the first convolution's input channels.

:func:`export` writes either to a file; ``python -m jaxface.onnx_export WEIGHTS_DIR NAME OUT.onnx`` does it from the
command line. Parity with the upstream golden fixtures: tests/components/test_onnx_backend.py.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

from jaxface._fs import write_bytes_atomically
from jaxface.models.mobilefacenet import MobileFaceNetConfig
from jaxface.models.retinaface import RetinaFaceConfig
from jaxface.weights import WeightsError, load_model

OPSET = 17
IR_VERSION = 8  # read by every onnxruntime since 1.10


def _onnx():
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError as exc:  # pragma: no cover - the extra is part of dev
        raise ImportError(
            "the ONNX export needs the 'onnx' package: pip install 'jaxface[onnx]'"
        ) from exc
    return onnx, TensorProto, helper, numpy_helper


class _Graph:
    """A tiny graph builder: unique names, initializers from numpy, one method per op used."""

    def __init__(self, name: str):
        self.onnx, self.TensorProto, self.helper, self.numpy_helper = _onnx()
        self.name = name
        self.nodes: list = []
        self.inits: list = []
        self.inputs: list = []
        self.outputs: list = []
        self._count = 0
        self._consts: dict = {}

    def fresh(self, hint: str) -> str:
        self._count += 1
        return f"{hint}_{self._count}"

    def const(self, value, hint: str = "c") -> str:
        arr = np.asarray(value)
        key = (arr.dtype.str, arr.shape, arr.tobytes()) if arr.size <= 16 else None
        if key is not None and key in self._consts:
            return self._consts[key]
        name = self.fresh(hint)
        self.inits.append(self.numpy_helper.from_array(arr, name))
        if key is not None:
            self._consts[key] = name
        return name

    def op(self, op_type: str, inputs: list[str], hint: str | None = None, **attrs) -> str:
        out = self.fresh(hint or op_type.lower())
        self.nodes.append(self.helper.make_node(op_type, inputs, [out], **attrs))
        return out

    def input(self, name: str, elem_type, shape) -> str:
        self.inputs.append(self.helper.make_tensor_value_info(name, elem_type, shape))
        return name

    def output(self, tensor: str, name: str, elem_type, shape) -> None:
        self.nodes.append(self.helper.make_node("Identity", [tensor], [name]))
        self.outputs.append(self.helper.make_tensor_value_info(name, elem_type, shape))

    def model(self, doc: str):
        graph = self.helper.make_graph(
            self.nodes, self.name, self.inputs, self.outputs, initializer=self.inits
        )
        model = self.helper.make_model(
            graph,
            opset_imports=[self.helper.make_opsetid("", OPSET)],
            producer_name="jaxface",
            doc_string=doc,
        )
        model.ir_version = IR_VERSION
        self.onnx.checker.check_model(model)
        return model

    # ---- layers ------------------------------------------------------------------------------------------------
    def conv(self, x: str, p: dict, *, stride=1, pad=0, depthwise=False, hint="conv") -> str:
        """Conv with Flax params ``p`` = {'kernel': HWIO, 'bias': (O,)}; torch-style symmetric padding."""
        kernel = np.asarray(p["kernel"], np.float32)
        kh, kw, cin, cout = kernel.shape
        w = np.ascontiguousarray(kernel.transpose(3, 2, 0, 1))  # OIHW; depthwise (C, 1, kh, kw)
        group = cout if depthwise else 1
        if depthwise and cin != 1:
            raise ValueError(f"{hint}: depthwise kernel must be (kh, kw, 1, C), got {kernel.shape}")
        bias = np.asarray(p["bias"], np.float32)
        return self.op(
            "Conv",
            [x, self.const(w, hint + "_w"), self.const(bias, hint + "_b")],
            hint,
            kernel_shape=[kh, kw],
            strides=[stride, stride],
            pads=[pad, pad, pad, pad],
            group=group,
        )

    def leaky(self, x: str, slope: float) -> str:
        return self.op("LeakyRelu", [x], alpha=float(slope))

    def act(self, kind: str | None, x: str, p: dict | None = None) -> str:
        if kind is None:
            return x
        if kind == "relu":
            return self.op("Relu", [x])
        if kind == "relu6":
            return self.op(
                "Clip", [x, self.const(np.float32(0.0)), self.const(np.float32(6.0))], "relu6"
            )
        if kind == "prelu":
            alpha = np.asarray(p["prelu"]["alpha"], np.float32).reshape(-1, 1, 1)
            return self.op("PRelu", [x, self.const(alpha, "alpha")])
        raise ValueError(f"unknown activation {kind!r}")

    # ---- shape helpers (int64 scalars / (N,1,1,1) tensors) -------------------------------------------------------
    def dim(self, x: str, axis: int) -> str:
        """(1,) int64: x.shape[axis]."""
        return self.op("Shape", [x], "dim", start=axis, end=axis + 1)


# ---- RetinaFace ------------------------------------------------------------------------------------------------


class _Valid:
    """Each frame's valid (h, w) at one resolution as two (N, 1, 1, 1) int64 tensors, and its cached mask."""

    def __init__(self, vh: str, vw: str):
        self.vh, self.vw = vh, vw
        self.mask: str | None = None

    def stride2(self, g: _Graph) -> "_Valid":
        # conv_out_hw for a 3x3 stride-2 conv with padding 1: (v + 2 - 3) // 2 + 1 (v >= 1, so Div = floor)
        one, two = g.const(np.int64(1)), g.const(np.int64(2))

        def half(v):
            return g.op("Add", [g.op("Div", [g.op("Sub", [v, one]), two]), one])

        return _Valid(half(self.vh), half(self.vw))


def _zero_outside(g: _Graph, x: str, valid: _Valid | None) -> str:
    """x (N, C, H, W) times the mask of each frame's valid region (jaxface.ops.conv.zero_outside)."""
    if valid is None:
        return x
    if valid.mask is None:
        zero, one = g.const(np.int64(0)), g.const(np.int64(1))
        h = g.op("Squeeze", [g.dim(x, 2), g.const(np.array([0], np.int64))])
        w = g.op("Squeeze", [g.dim(x, 3), g.const(np.array([0], np.int64))])
        rows = g.op("Reshape", [g.op("Range", [zero, h, one]), g.const(np.array([1, 1, -1, 1]))])
        cols = g.op("Reshape", [g.op("Range", [zero, w, one]), g.const(np.array([1, 1, 1, -1]))])
        inside = g.op("And", [g.op("Less", [rows, valid.vh]), g.op("Less", [cols, valid.vw])])
        valid.mask = g.op("Cast", [inside], "mask", to=g.TensorProto.FLOAT)
    return g.op("Mul", [x, valid.mask])


def _upsample_nearest_to(g: _Graph, x: str, like: str) -> str:
    """torch F.interpolate(nearest, size=like's H, W): source index min(floor(dst * float32(in / out)), in - 1)."""
    out = x
    for axis in (2, 3):
        n_in = g.op("Cast", [g.dim(x, axis)], to=g.TensorProto.FLOAT)
        n_out_i = g.dim(like, axis)
        n_out = g.op("Cast", [n_out_i], to=g.TensorProto.FLOAT)
        scale = g.op("Div", [n_in, n_out])
        dst = g.op(
            "Cast",
            [
                g.op(
                    "Range",
                    [
                        g.const(np.int64(0)),
                        g.op("Squeeze", [n_out_i, g.const(np.array([0], np.int64))]),
                        g.const(np.int64(1)),
                    ],
                )
            ],
            to=g.TensorProto.FLOAT,
        )
        src = g.op("Cast", [g.op("Floor", [g.op("Mul", [dst, scale])])], to=g.TensorProto.INT64)
        last = g.op("Sub", [g.dim(x, axis), g.const(np.array([1], np.int64))])
        src = g.op("Min", [src, last])
        out = g.op("Gather", [out, src], "upsample", axis=axis)
    return out


def retinaface_graph(params: dict, config=None, *, border_exact: bool = True):
    """The RetinaFace-MobileNet0.25 network as an onnx.ModelProto (see the module docstring for its signature)."""

    c = config if config is not None else RetinaFaceConfig()
    g = _Graph("retinaface")
    s = c.leaky_slope
    frames = g.input("frames", g.TensorProto.UINT8, ["N", "H", "W", 3])
    # transpose the uint8 bytes first: the mean is then one scalar per plane (a broadcast over the last axis of
    # NHWC took 13 % of onnxruntime's time, the transpose of floats another 6 %)
    x = g.op("Transpose", [frames], "nchw", perm=[0, 3, 1, 2])
    x = g.op("Cast", [x], to=g.TensorProto.FLOAT)
    x = g.op("Sub", [x, g.const(np.asarray(c.mean_bgr, np.float32).reshape(1, 3, 1, 1))])
    valid = None
    if border_exact:
        hw = g.op("Cast", [g.input("image_hw", g.TensorProto.INT32, ["N", 2])], to=7)

        def column(k):
            part = g.op(
                "Slice",
                [hw, g.const(np.array([k], np.int64)), g.const(np.array([k + 1], np.int64))]
                + [g.const(np.array([1], np.int64))],
            )
            return g.op("Unsqueeze", [part, g.const(np.array([2, 3], np.int64))])

        valid = _Valid(column(0), column(1))

    body = params["body"]
    feats, valids = [], []
    for stage_name, blocks in (("stage1", c.stage1), ("stage2", c.stage2), ("stage3", c.stage3)):
        p, offset = body[stage_name], 0
        if stage_name == "stage1":
            x = g.conv(_zero_outside(g, x, valid), p["0"]["conv"], stride=2, pad=1, hint="stem")
            x = g.leaky(x, s)
            valid = valid.stride2(g) if valid is not None else None
            offset = 1
        for i, (_, stride) in enumerate(blocks):
            q = p[str(i + offset)]
            x = g.conv(
                _zero_outside(g, x, valid), q["dw"], stride=stride, pad=1, depthwise=True, hint="dw"
            )
            x = g.leaky(x, s)
            x = g.leaky(g.conv(x, q["pw"], hint="pw"), s)
            if stride == 2 and valid is not None:
                valid = valid.stride2(g)
        feats.append(x)
        valids.append(valid)

    fp = params["fpn"]

    def cba(x, p, k, slope, v):
        y = g.conv(_zero_outside(g, x, v) if k > 1 else x, p["conv"], pad=k // 2)
        return y if slope is None else g.leaky(y, slope)

    out1 = cba(feats[0], fp["output1"], 1, s, None)
    out2 = cba(feats[1], fp["output2"], 1, s, None)
    out3 = cba(feats[2], fp["output3"], 1, s, None)
    out2 = g.op("Add", [out2, _upsample_nearest_to(g, out3, out2)])
    out2 = cba(out2, fp["merge2"], 3, s, valids[1])
    out1 = g.op("Add", [out1, _upsample_nearest_to(g, out2, out1)])
    out1 = cba(out1, fp["merge1"], 3, s, valids[0])

    ssh = []
    for i, (f, v) in enumerate(zip([out1, out2, out3], valids)):
        p = params[f"ssh{i + 1}"]
        conv3 = cba(f, p["conv3X3"], 3, None, v)
        c5_1 = cba(f, p["conv5X5_1"], 3, s, v)
        conv5 = cba(c5_1, p["conv5X5_2"], 3, None, v)
        c7_2 = cba(c5_1, p["conv7X7_2"], 3, s, v)
        conv7 = cba(c7_2, p["conv7x7_3"], 3, None, v)
        ssh.append(g.op("Relu", [g.op("Concat", [conv3, conv5, conv7], axis=1)]))

    def heads(k, name):
        outs = []
        for i, f in enumerate(ssh):
            y = g.conv(f, params[f"{name}_{i}"]["conv1x1"], hint=name)
            y = g.op("Transpose", [y], perm=[0, 2, 3, 1])
            outs.append(g.op("Reshape", [y, g.const(np.array([0, -1, k], np.int64))]))
        return g.op("Concat", outs, axis=1)

    loc, conf, landms = heads(4, "BboxHead"), heads(2, "ClassHead"), heads(10, "LandmarkHead")
    conf = g.op("Softmax", [conf], axis=-1)
    g.output(loc, "loc", g.TensorProto.FLOAT, ["N", "P", 4])
    g.output(conf, "conf", g.TensorProto.FLOAT, ["N", "P", 2])
    g.output(landms, "landms", g.TensorProto.FLOAT, ["N", "P", 10])
    return g.model(
        "RetinaFace-MobileNet0.25 from jaxface converted params: frames (N,H,W,3) uint8 BGR"
        + (", image_hw (N,2) int32" if border_exact else "")
        + " -> loc, conf (softmax), landms"
    )


# ---- MobileFaceNet ---------------------------------------------------------------------------------------------


def mobilefacenet_graph(params: dict, config):
    """A MobileFaceNet variant as an onnx.ModelProto: crops (N, h, w, 3) float32 BGR 0-255 -> embedding (N, D)."""
    cfg = config
    g = _Graph(f"mobilefacenet_{cfg.variant}")
    h, w = cfg.input_size
    crops = g.input("crops", g.TensorProto.FLOAT, ["N", h, w, 3])
    x = g.op("Transpose", [crops], "nchw", perm=[0, 3, 1, 2])
    x = g.op("Sub", [x, g.const(np.asarray(cfg.mean_bgr, np.float32).reshape(1, 3, 1, 1))])
    x = g.op("Div", [x, g.const(np.asarray(cfg.std_bgr, np.float32).reshape(1, 3, 1, 1))])
    stem = dict(params["conv1"]["conv"])
    if (
        cfg.rgb_input
    ):  # the network reads RGB: flip the kernel's input channels instead of the crops
        stem["kernel"] = np.asarray(stem["kernel"])[:, :, ::-1, :]
    x = g.act(cfg.activation, g.conv(x, stem, stride=2, pad=1, hint="conv1"), params["conv1"])
    p = params["conv2_dw"]
    kind = cfg.stem_activation if cfg.stem_pointwise else cfg.activation
    x = g.act(kind, g.conv(x, p["conv"], pad=1, depthwise=True, hint="conv2_dw"), p)
    if cfg.stem_pointwise:
        p = params["conv2_pw"]
        x = g.act(cfg.stem_activation, g.conv(x, p["conv"], hint="conv2_pw"), p)
    channels, index = cfg.stem_channels, 0
    for _, cout, n, first_stride in cfg.bottlenecks:
        for i in range(n):
            stride = first_stride if i == 0 else 1
            p = params[f"bottleneck_{index}"]
            y = g.act(cfg.activation, g.conv(x, p["expand"]["conv"], hint="expand"), p["expand"])
            q = p["depthwise"]
            y = g.conv(y, q["conv"], stride=stride, pad=1, depthwise=True, hint="depthwise")
            y = g.act(cfg.activation, y, q)
            y = g.conv(y, p["project"]["conv"], hint="project")
            x = g.op("Add", [x, y], "residual") if stride == 1 and channels == cout else y
            channels, index = cout, index + 1
    p = params["conv_6_sep"]
    x = g.act(cfg.activation, g.conv(x, p["conv"], hint="conv_6_sep"), p)
    x = g.conv(x, params["conv_6_dw"], depthwise=True, hint="gdc")  # the whole map: (N, C, 1, 1)
    x = g.op("Flatten", [x], axis=1)
    lin = params["linear"]
    emb = g.op(
        "Gemm",
        [
            x,
            g.const(np.asarray(lin["kernel"], np.float32), "linear_w"),
            g.const(np.asarray(lin["bias"], np.float32), "linear_b"),
        ],
        "linear",
    )
    g.output(emb, "embedding", g.TensorProto.FLOAT, ["N", cfg.embedding_size])
    return g.model(
        f"MobileFaceNet {cfg.name} from jaxface converted params: crops (N,{h},{w},3) float32 BGR 0-255 -> "
        "raw embedding (N, D)"
    )


# ---- from a weights directory ----------------------------------------------------------------------------------


def graph_for(weights_dir, name: str, **kwargs):
    """(onnx.ModelProto, model.json record) of a converted model: kind 'retinaface' or 'mobilefacenet'."""

    params, meta = load_model(Path(weights_dir).expanduser(), name, ("retinaface", "mobilefacenet"))
    if meta["kind"] == "retinaface":
        return retinaface_graph(params, RetinaFaceConfig.from_dict(meta["config"]), **kwargs), meta

    return mobilefacenet_graph(params, MobileFaceNetConfig.from_dict(meta["config"])), meta


def export(model, path: str | Path) -> Path:
    """Write an onnx.ModelProto to ``path`` through a unique temporary file beside it, synced and renamed once (a
    failed write leaves no half-written file and raises OSError)."""

    path = Path(path)
    write_bytes_atomically(path, model.SerializeToString())
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m jaxface.onnx_export",
        description="Write the ONNX graph of a converted RetinaFace or MobileFaceNet.",
    )
    ap.add_argument("weights", help="weights directory (python -m weights_convert output)")
    ap.add_argument("name", help="converted model name, e.g. retinaface or mobilefacenet")
    ap.add_argument("out", help="output .onnx file")
    ap.add_argument(
        "--no-border-exact",
        action="store_true",
        help="RetinaFace without the image_hw input (frames fill their canvas)",
    )
    args = ap.parse_args(argv)

    try:
        kwargs = {"border_exact": False} if args.no_border_exact else {}
        model, meta = graph_for(args.weights, args.name, **kwargs)
    except WeightsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        export(model, args.out)
    except OSError as exc:
        print(f"error: {args.out}: cannot write ({exc})", file=sys.stderr)
        return 1
    print(f"wrote {args.out} ({meta['kind']} {args.name})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
