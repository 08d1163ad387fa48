"""Face embeddings: alignment + MobileFaceNet + L2 normalisation, as pure jittable functions and a thin loader class.

Pure functions (params are arguments, the model config is static):

* :func:`embed_aligned` ``(params, crops_bgr (N, h, w, 3), *, config) -> (N, D)`` for crops already aligned;
* :func:`embed_faces` ``(params, frames_uint8 (C, H, W, 3) BGR, landmarks5 (C, K, 5, 2), valid (C, K), *, config)
  -> (C, K, D)``: aligns every face of every camera to the variant's template (112x112 or 112x96), applies the
  variant's own preprocessing, embeds and L2-normalises. Invalid slots give zero vectors.

:class:`Recognizer` loads a converted recogniser by name from a weights directory and compiles those functions once per
input shape (face counts are padded to a few buckets so that varying numbers of faces do not recompile).
"""

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxface.exported import cached_jit
from jaxface.models.mobilefacenet import (
    MobileFaceNet,
    MobileFaceNetConfig,
    l2_normalize,
    preprocess,
)
from jaxface.ops.align import align_faces, template_for
from jaxface.weights import default_weights_dir, load_model

DEFAULT_RECOGNIZER = "mobilefacenet"
# Face-count buckets of Recognizer.embed_aligned (more faces go in chunks of the largest bucket).
BATCH_BUCKETS = (1, 8, 32, 128)
# Command-line tools skip the 1-face bucket: one compile fewer matters more there than 7 padded faces (~0.1 s).
CLI_BUCKETS = (8, 32, 128)


def _network(params, x, config: MobileFaceNetConfig, chunk_size: int | None, count=None):
    """Raw embeddings of preprocessed input x (N, h, w, 3). With ``chunk_size`` the batch runs as a sequential
    ``lax.map`` over chunks of that many faces (padded up to a multiple), which keeps activations cache-sized on CPU
    (experiments/bench_recognition.py: 2-3x faster than one batch of 128).

    ``count`` (a traced integer, with ``chunk_size``): only the chunks holding rows ``[0, count)`` are computed (a
    loop with a run-time trip count), the rows after them are zero; so a batch padded to a fixed bucket costs what
    its faces cost, not what the bucket costs. Each computed chunk is the same computation as without ``count``."""
    model = MobileFaceNet(config)
    apply = lambda batch: model.apply({"params": params}, batch)[0]  # noqa: E731
    n = x.shape[0]
    if chunk_size is None or n <= chunk_size:
        return apply(x)
    padded = -(-n // chunk_size) * chunk_size
    if padded != n:
        x = jnp.concatenate([x, jnp.zeros((padded - n, *x.shape[1:]), x.dtype)])
    if count is not None:
        todo = (jnp.clip(count, 0, n) + chunk_size - 1) // chunk_size

        def body(i, out):
            chunk = jax.lax.dynamic_slice_in_dim(x, i * chunk_size, chunk_size)
            return jax.lax.dynamic_update_slice_in_dim(out, apply(chunk), i * chunk_size, 0)

        # the output's shape from the config: asking jax.eval_shape would trace the network once more
        out = jnp.zeros((padded, config.embedding_size), jnp.float32)
        return jax.lax.fori_loop(0, todo, body, out)[:n]
    chunks = x.reshape(padded // chunk_size, chunk_size, *x.shape[1:])
    return jax.lax.map(apply, chunks).reshape(padded, -1)[:n]


def embed_aligned(params, crops_bgr, *, config: MobileFaceNetConfig, chunk_size: int | None = None):
    """L2-normalised embeddings of aligned crops.

    Args:
        params: converted MobileFaceNet params (nested dict).
        crops_bgr: (N, h, w, 3) BGR crops, uint8 or float 0-255, (h, w) = ``config.input_size``.
        config: the recogniser's config (static).
        chunk_size: optional static chunking of the batch (see :func:`_network`).

    Returns:
        (N, D) float32 unit vectors.
    """
    if tuple(crops_bgr.shape[1:]) != (*config.input_size, 3):
        raise ValueError(
            f"{config.name} expects aligned crops (N, {config.input_size[0]}, {config.input_size[1]}, 3), "
            f"got {tuple(crops_bgr.shape)}"
        )
    return l2_normalize(_network(params, preprocess(crops_bgr, config), config, chunk_size))


def embed_faces(
    params,
    frames_uint8,
    landmarks5,
    valid,
    *,
    config: MobileFaceNetConfig,
    chunk_size: int | None = None,
    compute_prefix: bool = False,
):
    """Align, preprocess, embed and L2-normalise every face of every camera.

    Args:
        params: converted MobileFaceNet params.
        frames_uint8: (C, H, W, 3) uint8 BGR frames.
        landmarks5: (C, K, 5, 2) float five points per face slot, frame pixels (left eye, right eye, nose, left
            mouth corner, right mouth corner; image-left first).
        valid: (C, K) bool mask of the slots holding a face.
        config: the recogniser's config (static): decides the crop size, template and normalisation.
        chunk_size: optional static chunking of the C*K crops.
        compute_prefix: with ``chunk_size``, run the network only on the chunks up to the last valid slot (in
            C*K order): the cost follows the faces when they are packed at the front of a padded batch.

    Returns:
        (C, K, D) float32 embeddings, unit length for valid slots and zero elsewhere.
    """
    c, k = landmarks5.shape[:2]
    crop_hw = tuple(config.input_size)
    crops, _, ok = align_faces(
        frames_uint8, landmarks5, valid, crop_hw=crop_hw, template=template_for(crop_hw)
    )
    flat = crops.reshape(c * k, *crop_hw, 3)
    count = None
    if compute_prefix:
        count = jnp.max(jnp.where(valid.reshape(-1), jnp.arange(1, c * k + 1), 0))
    emb = l2_normalize(
        _network(params, preprocess(flat, config), config, chunk_size, count)
    ).reshape(c, k, -1)
    return jnp.where(ok[..., None], emb, 0.0)


@functools.cache
def compiled_functions(config: MobileFaceNetConfig, chunk_size: int | None):
    """(embed_aligned, embed_faces, align) jitted for one config; shared by every Recognizer of that config, so a
    second instance (or a second CLI command in one process) reuses the compiled code. The two embeddings keep
    their traced programs between processes (jaxface.exported) while the compilation cache is on."""

    crop_hw = tuple(config.input_size)
    static = {"config": config, "chunk_size": chunk_size}
    return (
        cached_jit(embed_aligned, static_argnames=tuple(static)).bind(**static),
        cached_jit(embed_faces, static_argnames=tuple(static)).bind(**static),
        jax.jit(functools.partial(align_faces, crop_hw=crop_hw, template=template_for(crop_hw))),
    )


def bucket_size(n: int, buckets: tuple[int, ...] = BATCH_BUCKETS) -> int:
    """Smallest bucket >= n, or a multiple of the largest bucket."""
    for b in buckets:
        if n <= b:
            return b
    top = buckets[-1]
    return -(-n // top) * top


class Recognizer:
    """A converted recogniser loaded from ``weights_dir/name``; compiled once per input shape.

    >>> rec = Recognizer("~/.cache/jaxface/weights", "mobilefacenet")     # doctest: +SKIP
    >>> rec.embed_aligned(crops_bgr_uint8).shape                          # doctest: +SKIP
    (33, 128)

    Args:
        weights_dir: weights directory (default: :func:`jaxface.weights.default_weights_dir`).
        name: the converted recogniser's sub-directory.
        chunk_size: the network runs batches as a sequential map over chunks of this many faces (CPU cache
            locality; see experiments/bench_recognition.py); None runs the whole batch at once.
        buckets: face counts that :meth:`embed_aligned` pads to (each is compiled once when first used).

    Attributes:
        name: the weights sub-directory name (e.g. 'mobilefacenet', 'mobilefacenet_xiaoccer', 'mobilefacenet512').
        config: its :class:`MobileFaceNetConfig` (variant, input size, embedding size, preprocessing).
        meta: the ``model.json`` record (source checkpoint, sha256...).
    """

    def __init__(
        self,
        weights_dir: str | Path | None = None,
        name: str = DEFAULT_RECOGNIZER,
        *,
        chunk_size: int | None = 4,
        buckets: tuple[int, ...] = BATCH_BUCKETS,
    ):

        weights_dir = (
            Path(weights_dir).expanduser() if weights_dir is not None else default_weights_dir()
        )
        params, meta = load_model(weights_dir, name, "mobilefacenet")
        self.weights_dir = weights_dir
        self.name = name
        self.meta = meta
        self.config = MobileFaceNetConfig.from_dict(meta["config"])
        # one transfer for the whole tree (tree_map(jnp.asarray) compiled one program per shape)
        self.params = jax.device_put(params)
        self.chunk_size = chunk_size
        if not buckets or any(b < 1 for b in buckets) or list(buckets) != sorted(buckets):
            raise ValueError(f"buckets must be increasing positive face counts, got {buckets}")
        self.buckets = tuple(int(b) for b in buckets)
        self._embed_aligned, self._embed_faces, self._align = compiled_functions(
            self.config, chunk_size
        )

    @property
    def embedding_size(self) -> int:
        return self.config.embedding_size

    @property
    def input_size(self) -> tuple[int, int]:
        """(height, width) of the aligned crop."""
        return tuple(self.config.input_size)

    @property
    def identity(self) -> dict:
        """What a gallery records to refuse embeddings of another model: name, variant, embedding size, weights hash."""
        return {
            "recognizer": self.name,
            "variant": self.config.name,
            "embedding_size": self.config.embedding_size,
            "weights_sha256": self.meta.get("source_sha256", ""),
        }

    def embed_aligned(self, crops_bgr) -> np.ndarray:
        """(N, h, w, 3) uint8 BGR aligned crops -> (N, D) float32 unit embeddings (numpy)."""
        crops = np.asarray(crops_bgr)
        if crops.ndim != 4 or tuple(crops.shape[1:]) != (*self.input_size, 3):
            raise ValueError(
                f"recognizer {self.name!r} ({self.config.name}) expects aligned crops (N, {self.input_size[0]}, "
                f"{self.input_size[1]}, 3), got {crops.shape}"
            )
        n = crops.shape[0]
        if n == 0:
            return np.zeros((0, self.embedding_size), np.float32)
        out = []
        top = self.buckets[-1]
        for start in range(0, n, top):
            part = crops[start : start + top]
            size = bucket_size(len(part), self.buckets)
            padded = np.zeros((size, *part.shape[1:]), part.dtype)
            padded[: len(part)] = part
            out.append(
                np.asarray(self._embed_aligned(self.params, jnp.asarray(padded)))[: len(part)]
            )
        return np.concatenate(out, axis=0)

    def embed(self, frames_bgr, landmarks5, valid) -> np.ndarray:
        """(C, H, W, 3) uint8 frames, (C, K, 5, 2) landmarks, (C, K) mask -> (C, K, D) embeddings (zeros where
        invalid). Compiled once per (C, H, W, K)."""
        frames = np.asarray(frames_bgr)
        landmarks5 = np.asarray(landmarks5, np.float32)
        valid = np.asarray(valid, bool)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(
                f"frames must be (C, H, W, 3) uint8 BGR, got {frames.shape} {frames.dtype}"
            )
        if (
            landmarks5.ndim != 4
            or landmarks5.shape[0] != frames.shape[0]
            or landmarks5.shape[2:] != (5, 2)
        ):
            raise ValueError(
                f"landmarks5 must be (C={frames.shape[0]}, K, 5, 2), got {landmarks5.shape}"
            )
        if valid.shape != landmarks5.shape[:2]:
            raise ValueError(f"valid must be (C, K) = {landmarks5.shape[:2]}, got {valid.shape}")
        return np.asarray(
            self._embed_faces(
                self.params, jnp.asarray(frames), jnp.asarray(landmarks5), jnp.asarray(valid)
            )
        )

    def align_image(self, image_bgr, landmarks5) -> np.ndarray:
        """The aligned uint8 crops (F, h, w, 3) of the F faces (F, 5, 2) of one BGR image of any size.

        The image is zero-padded to a multiple of 128 px (equivalent to the warp's border 0) and F to a multiple of
        8, so photos of many sizes share a few compiled alignment shapes.
        """
        image = np.asarray(image_bgr)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image must be (H, W, 3) uint8 BGR, got {image.shape} {image.dtype}")
        landmarks5 = np.asarray(landmarks5, np.float32).reshape(-1, 5, 2)
        f = landmarks5.shape[0]
        if f == 0:
            return np.zeros((0, *self.input_size, 3), np.uint8)
        h, w = image.shape[:2]
        canvas = np.zeros((1, -(-h // 128) * 128, -(-w // 128) * 128, 3), np.uint8)
        canvas[0, :h, :w] = image
        k = -(-f // 8) * 8
        lm = np.zeros((1, k, 5, 2), np.float32)
        lm[0, :f] = landmarks5
        valid = np.zeros((1, k), bool)
        valid[0, :f] = True
        crops, _, _ = self._align(jnp.asarray(canvas), jnp.asarray(lm), jnp.asarray(valid))
        return np.asarray(crops[0, :f]).astype(np.uint8)

    def embed_image(self, image_bgr, landmarks5) -> np.ndarray:
        """Embeddings (F, D) of the F faces (F, 5, 2) of one image (alignment and network compiled per bucket, not
        per image size)."""
        return self.embed_aligned(self.align_image(image_bgr, landmarks5))
