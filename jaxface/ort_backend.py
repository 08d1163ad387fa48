"""The optional onnxruntime CPU path for the two networks (``pip install 'jaxface[onnx]'``).

Only the networks move: the graphs come from our converted params (:mod:`jaxface.onnx_export`), and everything
around them stays the JAX code it is on the JAX path:

* :class:`OrtDetector`: NHWC uint8 BGR canvases (N, H, W, 3) and each frame's real size (N, 2) in, the raw heads
  ``loc``, ``conf`` (softmax) and ``landms`` out, so prior decoding, top-k, NMS and SORT are the jitted
  :func:`jaxface.detector.detections_from_heads` and ``tracking.step``. Border-exact as the Flax network: a frame on
  a larger canvas gives the heads it gives alone (it runs at its own size).
* :class:`OrtRecognizer`: aligned crops (N, h, w, 3) BGR 0-255 (from :func:`jaxface.ops.align.align_faces`) in, the
  raw embeddings (N, D) out (:meth:`OrtRecognizer.embed` L2-normalises them as ``jaxface.recognizer`` does).

Sessions run with ``intra_op_num_threads`` = the cores given to the process (``os.sched_getaffinity``) unless told
otherwise, one inter-op thread, sequential execution and all graph optimisations; they are created once and reused
for every shape (the graphs have dynamic batch and, for the detector, dynamic height and width). Parity against
the upstream golden fixtures: tests/components/test_onnx_backend.py.
"""

import os

import numpy as np

BACKENDS = ("jax", "onnxruntime")


def available() -> bool:
    """Whether onnxruntime and onnx can be imported here."""
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def require() -> None:
    """Raise ImportError with the install hint when the onnxruntime path is not installed."""
    if not available():
        raise ImportError(
            "the onnxruntime backend needs the 'onnx' extra: pip install 'jaxface[onnx]' "
            "(onnx and onnxruntime)"
        )


def default_threads() -> int:
    """The CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def make_session(model, threads: int | None = None, *, spinning: bool = True):
    """An onnxruntime CPU InferenceSession of an onnx.ModelProto (or its bytes)."""
    require()
    import onnxruntime as ort

    threads = default_threads() if threads is None else int(threads)
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    if not spinning:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    data = model if isinstance(model, (bytes, bytearray)) else model.SerializeToString()
    return ort.InferenceSession(bytes(data), so, providers=["CPUExecutionProvider"])


def _host(tree):
    """A params tree (numpy or JAX arrays) as float32 numpy arrays."""
    if isinstance(tree, dict):
        return {k: _host(v) for k, v in tree.items()}
    return np.asarray(tree, np.float32)


class OrtDetector:
    """RetinaFace in onnxruntime, from converted params and their ``RetinaFaceConfig``.

    Border-exact by construction: frames that fill the canvas run as one batch; a frame smaller than the canvas
    runs at its own size (frames of one size together) and its heads are placed at its priors' positions in the
    canvas layout, so it gets exactly the heads it gets alone. The other priors of a smaller frame hold zeros (score
    0); :func:`jaxface.detector.detections_from_heads` drops them anyway (``valid_prior_mask``). This costs what the
    frame's own pixels cost, where masking inside the graph (``retinaface_graph(border_exact=True)``) ran 1.6-2x
    slower than the plain graph in onnxruntime (docs/speed.md).
    """

    def __init__(self, params, model_config, *, threads: int | None = None, spinning: bool = True):
        from jaxface.onnx_export import retinaface_graph

        self.model_config = model_config
        self.threads = default_threads() if threads is None else int(threads)
        graph = retinaface_graph(_host(params), model_config, border_exact=False)
        self._session = make_session(graph, self.threads, spinning=spinning)

    @classmethod
    def from_detector(cls, detector, **kwargs) -> "OrtDetector":
        """The same weights as a loaded :class:`jaxface.detector.FaceDetector`."""
        return cls(detector.params, detector.model_config, **kwargs)

    def _run(self, frames: np.ndarray):
        return self._session.run(None, {"frames": np.ascontiguousarray(frames)})

    def heads(self, frames_uint8, image_hw) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(loc (N, P, 4), conf (N, P, 2), landms (N, P, 10)) float32 of canvases (N, H, W, 3) uint8 with real
        sizes (N, 2) in their top-left corners; P and the prior order are the canvas's (``prior_boxes``)."""
        from jaxface.models.retinaface import level_sizes

        frames = np.asarray(frames_uint8)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(
                f"frames must be (N, H, W, 3) uint8 BGR, got {frames.shape} {frames.dtype}"
            )
        hw = np.asarray(image_hw, np.int64).reshape(-1, 2)
        n, height, width = frames.shape[:3]
        if hw.shape[0] != n:
            raise ValueError(f"image_hw must be (N={n}, 2), got {hw.shape}")
        if ((hw < 0) | (hw > np.asarray([height, width]))).any():
            raise ValueError(
                f"image_hw must lie inside the ({height}, {width}) canvas, got {hw.tolist()}"
            )
        if (hw == np.asarray([height, width])).all():
            return tuple(self._run(frames))
        cfg = self.model_config
        canvas_levels = level_sizes(cfg, height, width)
        a = cfg.num_anchors
        # per head and level a (N, fh, fw, A, k) array of zeros (score 0 where no frame's prior is)
        levels = [
            [np.zeros((n, fh, fw, a, k), np.float32) for fh, fw in canvas_levels]
            for k in (4, 2, 10)
        ]
        for h, w in {tuple(v) for v in hw.tolist()}:
            if h < 1 or w < 1:
                continue  # no frame: no heads
            idx = np.nonzero((hw[:, 0] == h) & (hw[:, 1] == w))[0]
            got = self._run(frames[idx, :h, :w])
            for per_level, src in zip(levels, got):
                start = 0
                for dst, (vh, vw) in zip(per_level, level_sizes(cfg, h, w)):
                    k = dst.shape[-1]
                    dst[idx, :vh, :vw] = src[:, start : start + vh * vw * a].reshape(
                        -1, vh, vw, a, k
                    )
                    start += vh * vw * a
        out = tuple(
            np.concatenate([lv.reshape(n, -1, lv.shape[-1]) for lv in per_level], axis=1)
            for per_level in levels
        )
        return out


class OrtRecognizer:
    """A MobileFaceNet variant in onnxruntime, from converted params and their ``MobileFaceNetConfig``."""

    def __init__(self, params, config, *, threads: int | None = None, spinning: bool = True):
        from jaxface.onnx_export import mobilefacenet_graph

        self.config = config
        self.threads = default_threads() if threads is None else int(threads)
        self._session = make_session(
            mobilefacenet_graph(_host(params), config), self.threads, spinning=spinning
        )

    @classmethod
    def from_recognizer(cls, recognizer, **kwargs) -> "OrtRecognizer":
        """The same weights as a loaded :class:`jaxface.recognizer.Recognizer`."""
        return cls(recognizer.params, recognizer.config, **kwargs)

    def raw(self, crops_bgr) -> np.ndarray:
        """(N, D) float32 raw embeddings of aligned crops (N, h, w, 3), uint8 or float 0-255 BGR."""
        crops = np.asarray(crops_bgr)
        h, w = self.config.input_size
        if crops.ndim != 4 or tuple(crops.shape[1:]) != (h, w, 3):
            raise ValueError(
                f"{self.config.name} expects aligned crops (N, {h}, {w}, 3), got {crops.shape}"
            )
        if crops.shape[0] == 0:
            return np.zeros((0, self.config.embedding_size), np.float32)
        crops = np.ascontiguousarray(crops, np.float32)
        return self._session.run(None, {"crops": crops})[0]

    def embed(self, crops_bgr) -> np.ndarray:
        """(N, D) float32 unit embeddings (a zero vector stays zero, as ``l2_normalize``)."""
        e = self.raw(crops_bgr)
        norm = np.sqrt(np.sum(e * e, axis=-1, keepdims=True))
        return e / np.maximum(norm, np.float32(1e-12))
