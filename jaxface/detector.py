"""Batched RetinaFace detection: a pure jitted ``detect_faces`` and the thin ``FaceDetector`` shell around it.

Everything from the uint8 frames to the final boxes (normalisation, network, prior decoding, score filter, top-k,
NMS, keep) runs inside one compiled function over a batch of frames. Shapes are static: the batch size, the canvas
size, ``pre_nms_topk`` candidates and ``max_faces`` outputs per frame. The number of faces is carried by a validity
mask, so it never causes a recompile.
"""

import os
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxface.exported import cached_jit
from jaxface.models.retinaface import RetinaFace, RetinaFaceConfig, prior_boxes, valid_prior_mask
from jaxface.ops.boxes import decode_boxes, decode_landmarks
from jaxface.ops.conv import ConvImpl
from jaxface.ops.nms import nms_fixed


@dataclass(frozen=True)
class DetectorConfig:
    """Post-processing settings. ``min_score``/``nms_iou`` are traced scalars (changing them never recompiles);
    ``pre_nms_topk``/``max_faces`` are static capacities."""

    min_score: float = 0.5
    nms_iou: float = 0.4  # upstream detect.py
    pre_nms_topk: int = 512
    max_faces: int = 64
    canvas_multiple: int = (
        128  # canvas sizes are rounded up to this, so photos of nearby sizes share one compile
    )

    def __post_init__(self):
        if not 0.0 <= self.min_score <= 1.0:
            raise ValueError(f"min_score must be in [0, 1], got {self.min_score}")
        if not 0.0 < self.nms_iou <= 1.0:
            raise ValueError(f"nms_iou must be in (0, 1], got {self.nms_iou}")
        if self.pre_nms_topk < 1 or self.max_faces < 1 or self.max_faces > self.pre_nms_topk:
            raise ValueError(
                f"need 1 <= max_faces <= pre_nms_topk, got max_faces={self.max_faces}, pre_nms_topk={self.pre_nms_topk}"
            )
        if self.canvas_multiple < 1 or self.canvas_multiple % 32:
            raise ValueError(
                f"canvas_multiple must be a positive multiple of 32, got {self.canvas_multiple}"
            )

    @classmethod
    def reference(cls, **override) -> "DetectorConfig":
        """The upstream detect.py post-processing (score > 0.02, NMS 0.4), with capacities large enough for crowds."""
        return cls(
            **{
                "min_score": 0.02,
                "nms_iou": 0.4,
                "pre_nms_topk": 2048,
                "max_faces": 750,
                **override,
            }
        )


class FaceDetections(NamedTuple):
    """Per frame, fixed capacity K = max_faces, sorted by descending score; entries with valid False are padding."""

    boxes: jax.Array  # (N, K, 4) float32, x1 y1 x2 y2 in pixels of the original frame
    scores: jax.Array  # (N, K) float32
    landmarks: (
        jax.Array
    )  # (N, K, 5, 2) float32 pixels: left eye, right eye, nose, left mouth, right mouth
    valid: jax.Array  # (N, K) bool
    num_candidates: (
        jax.Array
    )  # (N,) int32 anchors above min_score (more than pre_nms_topk means truncation)
    num_kept: jax.Array  # (N,) int32 boxes after NMS (more than max_faces means truncation)


def _postprocess_one(
    loc,
    conf,
    landms,
    priors,
    canvas_wh,
    prior_ok,
    min_score,
    nms_iou,
    *,
    variances,
    pre_nms_topk,
    max_faces,
):
    """One frame: ``prior_ok`` (P,) marks the priors of the frame's valid feature maps (the others see padding)."""
    scores = conf[:, 1]
    candidate = (scores > min_score) & prior_ok
    masked = jnp.where(candidate, scores, -1.0)
    top_scores, top_idx = jax.lax.top_k(masked, pre_nms_topk)
    top_valid = top_scores > min_score
    scale = jnp.concatenate([canvas_wh, canvas_wh])
    boxes = decode_boxes(loc[top_idx], priors[top_idx], variances) * scale
    lmk = decode_landmarks(landms[top_idx], priors[top_idx], variances) * canvas_wh
    keep = nms_fixed(boxes, top_scores, top_valid, nms_iou)
    rank = jnp.where(keep, jnp.arange(pre_nms_topk), pre_nms_topk + jnp.arange(pre_nms_topk))
    order = jnp.argsort(rank)[:max_faces]
    return (
        boxes[order],
        jnp.where(keep[order], top_scores[order], 0.0),
        lmk[order],
        keep[order],
        jnp.sum(candidate).astype(jnp.int32),
        jnp.sum(keep).astype(jnp.int32),
    )


@cached_jit(static_argnames=("model_config", "pre_nms_topk", "max_faces", "impl"))
def detect_faces(
    params,
    frames_uint8,
    image_hw,
    min_score,
    nms_iou,
    *,
    model_config: RetinaFaceConfig,
    pre_nms_topk: int = 512,
    max_faces: int = 64,
    impl: ConvImpl = ConvImpl(),
) -> FaceDetections:
    """Detect faces in a batch of BGR frames.

    Args:
        params: converted RetinaFace params (the ``params`` collection).
        frames_uint8: (N, H, W, 3) uint8 BGR canvases; frames smaller than the canvas sit in the top-left corner
            (padded with anything: the network sees zeros outside each frame, as the frame alone would).
        image_hw: (N, 2) int32 real height and width of each frame inside its canvas.
        min_score, nms_iou: scalars.
        impl: how the convolutions are computed (static; ops.conv.ConvImpl).

    A frame gives the same detections on any canvas as alone (up to float32 rounding): the network zeroes the
    activations outside each frame's valid region before every convolution wider than 1x1, and only the priors of
    the frame's valid feature maps are candidates (tests/test_border_exact.py).
    """
    x = frames_uint8.astype(jnp.float32) - jnp.asarray(model_config.mean_bgr, jnp.float32)
    image_hw = jnp.asarray(image_hw, jnp.int32)
    heads, _ = RetinaFace(model_config, impl).apply({"params": params}, x, valid_hw=image_hw)
    return detections_from_heads(
        heads["loc"],
        heads["conf"],
        heads["landms"],
        image_hw,
        min_score,
        nms_iou,
        canvas_hw=frames_uint8.shape[1:3],
        model_config=model_config,
        pre_nms_topk=pre_nms_topk,
        max_faces=max_faces,
    )


def detections_from_heads(
    loc,
    conf,
    landms,
    image_hw,
    min_score,
    nms_iou,
    *,
    canvas_hw: tuple[int, int],
    model_config: RetinaFaceConfig,
    pre_nms_topk: int = 512,
    max_faces: int = 64,
) -> FaceDetections:
    """The post-processing of :func:`detect_faces` (pure, jittable): raw heads loc (N, P, 4), conf (N, P, 2, after
    softmax) and landms (N, P, 10) of (H, W) = ``canvas_hw`` canvases -> prior decoding, the valid-prior rule, score
    filter, top-k, NMS and keep. The onnxruntime path (jaxface.ort_backend) feeds its heads here."""
    image_hw = jnp.asarray(image_hw, jnp.int32)
    h, w = (int(v) for v in canvas_hw)
    prior_ok = valid_prior_mask(model_config, (h, w), image_hw)
    priors = jnp.asarray(prior_boxes(model_config, h, w))
    canvas_wh = jnp.asarray([w, h], jnp.float32)
    post = partial(
        _postprocess_one,
        variances=model_config.variances,
        pre_nms_topk=min(pre_nms_topk, priors.shape[0]),
        max_faces=min(max_faces, pre_nms_topk, priors.shape[0]),
    )
    out = jax.vmap(post, in_axes=(0, 0, 0, None, None, 0, None, None))(
        loc,
        conf,
        landms,
        priors,
        canvas_wh,
        prior_ok,
        min_score,
        nms_iou,
    )
    boxes, scores, lmk, valid, ncand, nkept = out
    pad = max_faces - boxes.shape[1]
    if pad > 0:  # tiny canvases have fewer anchors than the requested capacity
        boxes = jnp.pad(boxes, ((0, 0), (0, pad), (0, 0)))
        scores = jnp.pad(scores, ((0, 0), (0, pad)))
        lmk = jnp.pad(lmk, ((0, 0), (0, pad), (0, 0), (0, 0)))
        valid = jnp.pad(valid, ((0, 0), (0, pad)))
    return FaceDetections(boxes, scores, lmk, valid, ncand, nkept)


def host_frame_sharding(batch: int):
    """A sharding that splits a batch of ``batch`` frames over this process's CPU devices, or None.

    XLA:CPU runs these small convnets on about one core (docs/speed.md); with the process started with several host
    devices (``JAX_NUM_CPU_DEVICES=2``, or ``jax.config.update("jax_num_cpu_devices", 2)`` before JAX is first used),
    each device runs its share of the frames on its own thread, with the same results. None when there is one
    device, the backend is not CPU, or no device count above 1 divides the batch.
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = jax.local_devices()
    if len(devices) < 2 or devices[0].platform != "cpu":
        return None
    n = max((k for k in range(1, len(devices) + 1) if batch % k == 0), default=1)
    if n < 2:
        return None
    return NamedSharding(Mesh(np.array(devices[:n]), ("frames",)), PartitionSpec("frames"))


class ImageError(ValueError):
    """An input image is missing, unreadable or unusable."""


def as_bgr_frame(image, source: str = "image") -> tuple[np.ndarray, str | None]:
    """Validate one image array: (H, W, 3) uint8 BGR. Grayscale is replicated to 3 channels and BGRA drops alpha
    (the returned note says so); anything else raises ImageError naming the source."""
    if image is None:
        raise ImageError(f"{source}: could not be read as an image")
    image = np.asarray(image)
    note = None
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        image = np.repeat(image.reshape(image.shape[0], image.shape[1], 1), 3, axis=2)
        note = "grayscale image: replicated to 3 channels"
    elif image.ndim == 3 and image.shape[2] == 4:
        image = image[:, :, :3]
        note = "4-channel image: alpha channel dropped"
    if image.ndim != 3 or image.shape[2] != 3:
        raise ImageError(f"{source}: expected an (H, W, 3) BGR image, got shape {image.shape}")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise ImageError(f"{source}: image has zero size {image.shape[:2]}")
    if image.dtype != np.uint8:
        if (
            np.issubdtype(image.dtype, np.floating)
            and image.size
            and float(np.nanmax(image)) <= 1.0
        ):
            raise ImageError(
                f"{source}: expected uint8 0-255 pixel values, got {image.dtype} in [0, 1]"
            )
        image = np.clip(image, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(image), note


# Photo size bounds. A photo's pixel count is read from its header before anything is decoded, by our own parser of
# the PNG IHDR, JPEG SOF, BMP, GIF, WebP, TIFF and PNM headers (a few bytes each; Pillow would be a new dependency for
# the same). OpenCV's own check (OPENCV_IO_MAX_IMAGE_PIXELS, default 2**30) lets a 30000 x 30000 PNG through to a
# 2.7 GB allocation. Files above MAX_DECODE_PIXELS (MAX_JPEG_PIXELS for JPEG) are refused; JPEGs are decoded at 1/2,
# 1/4 or 1/8 size by libjpeg's scaled decode, other formats at full size, then shrunk (cv2.INTER_AREA) to at most
# ``max_pixels``.
MAX_IMAGE_PIXELS = 1 << 25  # read_image's default output bound: 33.5 megapixels (an 8K frame fits)
PHOTO_MAX_PIXELS = 1 << 22  # what the photo commands detect on: 4.2 megapixels (2048 x 2048)
# 134 megapixels decoded at full size at most (a 10000 x 10000 PNG fits)
MAX_DECODE_PIXELS = 1 << 27
MAX_JPEG_PIXELS = 1 << 29  # 537 megapixels: the most for a JPEG (decoded at 1/2, 1/4 or 1/8)
MAX_FILE_BYTES = 1 << 29  # 512 MiB
# OpenCV's limit as a second line of defence (it takes effect when cv2 has not read it yet in this process)
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(MAX_JPEG_PIXELS))


class ImageHeader(NamedTuple):
    format: str  # 'PNG', 'JPEG', ...
    width: int
    height: int
    channels: int | None = None  # when the header says it


def _be(data, at: int, n: int) -> int:
    return int.from_bytes(bytes(data[at : at + n]), "big")


def _le(data, at: int, n: int) -> int:
    return int.from_bytes(bytes(data[at : at + n]), "little")


def _jpeg_header(data) -> ImageHeader | None:
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            return None
        length = _be(data, i + 2, 2)
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 10 > n:
                return None
            return ImageHeader("JPEG", _be(data, i + 7, 2), _be(data, i + 5, 2), int(data[i + 9]))
        i += 2 + length
    return None


def _tiff_header(data) -> ImageHeader | None:
    order = "little" if bytes(data[:2]) == b"II" else "big"

    def u(at, k):
        return int.from_bytes(bytes(data[at : at + k]), order)

    big = u(2, 2) == 43  # BigTIFF
    at = u(8, 8) if big else u(4, 4)
    count_size, entry_size, value_at = (8, 20, 12) if big else (2, 12, 8)
    if at + count_size > len(data):
        return None
    count = u(at, count_size)
    dims = {}
    for k in range(min(count, 4096)):
        e = at + count_size + k * entry_size
        if e + entry_size > len(data):
            break
        tag, kind = u(e, 2), u(e + 2, 2)
        if tag in (256, 257):
            dims[tag] = u(e + value_at, 2) if kind == 3 else u(e + value_at, 4)
    if 256 not in dims or 257 not in dims:
        return None
    return ImageHeader("TIFF", dims[256], dims[257])


def _pnm_header(data) -> ImageHeader | None:
    tokens, i, n = [], 2, min(len(data), 4096)
    while len(tokens) < 2 and i < n:
        c = chr(data[i])
        if c == "#":
            while i < n and data[i] not in (10, 13):
                i += 1
        elif c.isspace():
            i += 1
        else:
            start = i
            while i < n and not chr(data[i]).isspace() and data[i] != ord("#"):
                i += 1
            tokens.append(bytes(data[start:i]))
    if len(tokens) < 2 or not all(t.isdigit() for t in tokens):
        return None
    return ImageHeader("PNM", int(tokens[0]), int(tokens[1]))


def image_header(data) -> ImageHeader | None:
    """Format and size of an encoded image from its first bytes, without decoding; None when the format is not
    one of PNG, JPEG, BMP, GIF, WebP, TIFF, PNM or the header is cut short."""
    head = bytes(data[:32])
    if head.startswith(b"\x89PNG\r\n\x1a\n") and head[12:16] == b"IHDR" and len(head) >= 26:
        channels = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}.get(head[25])
        return ImageHeader("PNG", _be(head, 16, 4), _be(head, 20, 4), channels)
    if head.startswith(b"\xff\xd8"):
        return _jpeg_header(data)
    if head.startswith(b"BM") and len(head) >= 26:
        if _le(head, 14, 4) == 12:  # OS/2 BITMAPCOREHEADER
            return ImageHeader("BMP", _le(head, 18, 2), _le(head, 20, 2))
        height = int.from_bytes(head[22:26], "little", signed=True)
        return ImageHeader(
            "BMP", abs(int.from_bytes(head[18:22], "little", signed=True)), abs(height)
        )
    if head[:6] in (b"GIF87a", b"GIF89a") and len(head) >= 10:
        return ImageHeader("GIF", _le(head, 6, 2), _le(head, 8, 2))
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP" and len(head) >= 30:
        kind = head[12:16]
        if kind == b"VP8 ":
            return ImageHeader("WebP", _le(head, 26, 2) & 0x3FFF, _le(head, 28, 2) & 0x3FFF)
        if kind == b"VP8L":
            bits = _le(head, 21, 4)
            return ImageHeader("WebP", (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1)
        if kind == b"VP8X":
            return ImageHeader("WebP", _le(head, 24, 3) + 1, _le(head, 27, 3) + 1)
        return None
    if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return _tiff_header(data)
    if len(head) >= 3 and head[0:1] == b"P" and head[1:2] in b"123456" and chr(head[2]).isspace():
        return _pnm_header(data)
    return None


class Photo(NamedTuple):
    """One image read from a file: BGR uint8 ``image`` (possibly downscaled), the ``note`` about any conversion,
    and the file's own size ``original_hw``. Multiply image coordinates by ``to_original`` (x, y) to get pixels of
    the file."""

    image: np.ndarray
    note: str | None
    original_hw: tuple[int, int]

    @property
    def to_original(self) -> tuple[float, float]:
        return (
            self.original_hw[1] / self.image.shape[1],
            self.original_hw[0] / self.image.shape[0],
        )

    @property
    def downscaled(self) -> bool:
        return tuple(self.image.shape[:2]) != tuple(self.original_hw)


def _join_notes(*notes) -> str | None:
    notes = [n for n in notes if n]
    return "; ".join(notes) if notes else None


def load_photo(path: str | Path, *, max_pixels: int = MAX_IMAGE_PIXELS) -> Photo:
    """Read an image file as BGR uint8 with at most ``max_pixels`` pixels, in memory bounded by the output size for
    JPEG and by MAX_DECODE_PIXELS for other formats. Larger photos are downscaled (keeping the aspect ratio, with a
    note saying from what to what); photos over MAX_DECODE_PIXELS (MAX_JPEG_PIXELS for JPEG), files over
    MAX_FILE_BYTES and formats whose size cannot be read from the header are refused. Raises ImageError naming the
    file and the problem."""
    import cv2

    path = Path(path)
    max_pixels = int(max_pixels)
    if max_pixels < 1:
        raise ValueError(f"max_pixels must be >= 1, got {max_pixels}")
    try:
        if not path.exists():
            raise ImageError(f"{path}: no such file")
        if path.is_dir():
            raise ImageError(f"{path}: is a directory, expected an image file")
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ImageError(
                f"{path}: file is {size / 2**20:.0f} MiB, more than the {MAX_FILE_BYTES >> 20} MiB a photo "
                "may have"
            )
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise ImageError(f"{path}: cannot read the file ({exc.strerror or exc})") from exc
    if data.size == 0:
        raise ImageError(f"{path}: file is empty")
    header = image_header(data)
    if header is None:
        raise ImageError(
            f"{path}: not a readable image: expected a PNG, JPEG, BMP, GIF, WebP, TIFF or PNM file, got "
            f"{data.size} bytes starting {bytes(data[:8])!r}"
        )
    w, h = header.width, header.height
    if w < 1 or h < 1:
        raise ImageError(f"{path}: {header.format} header declares a zero size ({w}x{h})")
    limit = MAX_JPEG_PIXELS if header.format == "JPEG" else MAX_DECODE_PIXELS
    if w * h > limit:
        raise ImageError(
            f"{path}: {header.format} header declares {w}x{h} = {w * h / 1e6:.0f} megapixels, more than "
            f"the {limit / 1e6:.0f} megapixels a {header.format} photo may have (refused without decoding)"
        )
    flags, factor = cv2.IMREAD_UNCHANGED, 1
    if header.format == "JPEG" and w * h > max_pixels:
        # the smallest scaled decode that still has max_pixels; cv2.resize takes it the rest of the way
        while factor < 8 and -(-w // (2 * factor)) * -(-h // (2 * factor)) >= max_pixels:
            factor *= 2
        reduced = {
            2: (cv2.IMREAD_REDUCED_COLOR_2, cv2.IMREAD_REDUCED_GRAYSCALE_2),
            4: (cv2.IMREAD_REDUCED_COLOR_4, cv2.IMREAD_REDUCED_GRAYSCALE_4),
            8: (cv2.IMREAD_REDUCED_COLOR_8, cv2.IMREAD_REDUCED_GRAYSCALE_8),
        }
        if factor > 1:
            # the EXIF orientation stays ignored, as IMREAD_UNCHANGED ignores it for photos decoded at full size
            flags = reduced[factor][header.channels == 1] | cv2.IMREAD_IGNORE_ORIENTATION
    image = cv2.imdecode(data, flags)
    del data
    if image is None:
        raise ImageError(
            f"{path}: not a readable image (corrupt or unsupported {header.format} data)"
        )
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    image, note = as_bgr_frame(image, str(path))
    original_hw = (h, w) if factor > 1 else tuple(int(v) for v in image.shape[:2])
    ih, iw = image.shape[:2]
    if ih * iw > max_pixels:
        scale = (max_pixels / (ih * iw)) ** 0.5
        size = (max(1, int(iw * scale + 1e-9)), max(1, int(ih * scale + 1e-9)))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    if image.shape[:2] != original_hw:
        note = _join_notes(
            note,
            f"downscaled from {original_hw[1]}x{original_hw[0]} to {image.shape[1]}x{image.shape[0]} "
            f"(at most {max_pixels} pixels)",
        )
    return Photo(image, note, original_hw)


def read_image(
    path: str | Path, *, max_pixels: int = MAX_IMAGE_PIXELS
) -> tuple[np.ndarray, str | None]:
    """Read an image file as BGR uint8 (see :func:`load_photo` for the size bounds); raises ImageError naming the
    file when it is missing, unreadable, too large or not an image."""
    photo = load_photo(path, max_pixels=max_pixels)
    return photo.image, photo.note


@dataclass
class Detections:
    """Host-side detections of one image (numpy)."""

    boxes: np.ndarray  # (F, 4) x1 y1 x2 y2 pixels
    scores: np.ndarray  # (F,)
    landmarks: np.ndarray  # (F, 5, 2) pixels
    source: str = ""
    note: str | None = None
    truncated: bool = False

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    def to_json(self) -> dict:
        faces = [
            {
                "box": [round(float(v), 2) for v in b],
                "score": round(float(s), 4),
                "landmarks": [[round(float(x), 2), round(float(y), 2)] for x, y in lm],
            }
            for b, s, lm in zip(self.boxes, self.scores, self.landmarks)
        ]
        out = {"source": self.source, "faces": faces}
        if self.note:
            out["note"] = self.note
        if self.truncated:
            out["truncated"] = True
        return out


def round_up(value: int, multiple: int) -> int:
    return -(-value // multiple) * multiple


def letterbox(
    frames: list[np.ndarray], canvas_hw: tuple[int, int], mean_bgr
) -> tuple[np.ndarray, np.ndarray]:
    """Place frames top-left on mean-filled canvases: (N, H, W, 3) uint8 and their real sizes (N, 2)."""
    h, w = canvas_hw
    canvas = np.empty((len(frames), h, w, 3), np.uint8)
    mean = np.asarray(np.round(mean_bgr), np.uint8)
    sizes = np.zeros((len(frames), 2), np.int32)
    for i, f in enumerate(frames):
        fh, fw = f.shape[:2]
        canvas[i, :fh, :fw] = f
        # fill only what the frame does not cover (filling the whole canvas first cost ~20x the copy)
        canvas[i, :fh, fw:] = mean
        canvas[i, fh:] = mean
        sizes[i] = (fh, fw)
    return canvas, sizes


class FaceDetector:
    """Loads converted RetinaFace weights once; detects faces in lists of images, batched.

    >>> det = FaceDetector("~/.cache/jaxface/weights")          # doctest: +SKIP
    >>> faces = det.detect([cv2.imread("group.jpg")])[0]       # doctest: +SKIP
    """

    def __init__(
        self,
        weights_dir: str | Path | None = None,
        name: str = "retinaface",
        config: DetectorConfig = DetectorConfig(),
        batch_size: int = 4,
    ):
        from jaxface.weights import default_weights_dir, load_model

        weights_dir = (
            Path(weights_dir).expanduser() if weights_dir is not None else default_weights_dir()
        )
        params, meta = load_model(weights_dir, name, "retinaface")
        self.model_config = RetinaFaceConfig.from_dict(meta["config"])
        # one transfer for the whole tree (tree_map(jnp.asarray) compiled one program per shape)
        self.params = jax.device_put(params)
        self.config = config
        self.batch_size = int(batch_size)
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.meta = meta
        self._replicated: dict = {}  # mesh -> params replicated on it (host_frame_sharding)

    def canvas_for(self, shapes: list[tuple[int, int]]) -> tuple[int, int]:
        m = self.config.canvas_multiple
        return round_up(max(s[0] for s in shapes), m), round_up(max(s[1] for s in shapes), m)

    def detect_arrays(
        self, canvas: np.ndarray, sizes: np.ndarray, min_score: float | None = None
    ) -> FaceDetections:
        """Run the compiled detector on prepared canvases (N, H, W, 3) uint8 with real sizes (N, 2); the frames are
        split over the host CPU devices when the process has several (:func:`host_frame_sharding`)."""
        params = self.params
        sharding = host_frame_sharding(len(canvas))
        if sharding is None:
            canvas, sizes = jnp.asarray(canvas), jnp.asarray(sizes)
        else:
            if sharding.mesh not in self._replicated:
                whole = jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())
                self._replicated[sharding.mesh] = jax.device_put(self.params, whole)
            params = self._replicated[sharding.mesh]
            canvas = jax.device_put(np.asarray(canvas), sharding)
            sizes = jax.device_put(np.asarray(sizes, np.int32), sharding)
        return detect_faces(
            params,
            canvas,
            sizes,
            jnp.float32(self.config.min_score if min_score is None else min_score),
            jnp.float32(self.config.nms_iou),
            model_config=self.model_config,
            pre_nms_topk=self.config.pre_nms_topk,
            max_faces=self.config.max_faces,
        )

    def detect(
        self, images: list, sources: list[str] | None = None, min_score: float | None = None
    ) -> list[Detections]:
        """Detect faces in each image (BGR arrays of any sizes). Images are batched ``batch_size`` at a time on a
        shared canvas; a short last batch is padded so the compiled shape stays the same.

        Raises ImageError for an unusable array (use ``detect_files`` to keep going past bad files).
        """
        sources = sources or [f"image[{i}]" for i in range(len(images))]
        prepared = [as_bgr_frame(img, src) for img, src in zip(images, sources)]
        results: list[Detections] = []
        for start in range(0, len(prepared), self.batch_size):
            chunk = prepared[start : start + self.batch_size]
            frames = [f for f, _ in chunk]
            canvas_hw = self.canvas_for([f.shape[:2] for f in frames])
            padded = frames + [frames[-1]] * (self.batch_size - len(frames))
            canvas, sizes = letterbox(padded, canvas_hw, self.model_config.mean_bgr)
            out = jax.device_get(self.detect_arrays(canvas, sizes, min_score))
            for i, (_, note) in enumerate(chunk):
                v = out.valid[i]
                results.append(
                    Detections(
                        boxes=out.boxes[i][v],
                        scores=out.scores[i][v],
                        landmarks=out.landmarks[i][v],
                        source=sources[start + i],
                        note=note,
                        truncated=bool(
                            out.num_kept[i] > self.config.max_faces
                            or out.num_candidates[i] > self.config.pre_nms_topk
                        ),
                    )
                )
        return results

    def detect_files(
        self,
        paths: list[str | Path],
        min_score: float | None = None,
        *,
        max_pixels: int = PHOTO_MAX_PIXELS,
    ):
        """Detect faces in image files, reading ``batch_size`` files at a time (memory does not grow with the number
        of files). A photo of more than ``max_pixels`` pixels is detected downscaled (its note says so) and its boxes
        and landmarks are still given in the file's own pixels. Returns (detections per readable file, list of
        (path, error message)) for the files that could not be used."""
        results, errors, chunk = [], [], []

        def flush():
            found = self.detect([ph.image for _, ph in chunk], [s for s, _ in chunk], min_score)
            results.extend(in_original_pixels(d, ph) for d, (_, ph) in zip(found, chunk))
            chunk.clear()

        for p in paths:
            try:
                chunk.append((str(p), load_photo(p, max_pixels=max_pixels)))
            except ImageError as exc:
                errors.append((str(p), str(exc)))
                continue
            if len(chunk) == self.batch_size:
                flush()
        if chunk:
            flush()
        return results, errors


def in_original_pixels(det: Detections, photo: Photo) -> Detections:
    """``det`` found on ``photo.image``, with boxes and landmarks in the file's own pixels and the photo's note."""
    note = _join_notes(det.note, photo.note)
    if not photo.downscaled:
        return replace(det, note=note)
    sx, sy = photo.to_original
    return replace(
        det,
        boxes=(det.boxes * np.asarray([sx, sy, sx, sy], np.float32)).astype(np.float32),
        landmarks=(det.landmarks * np.asarray([sx, sy], np.float32)).astype(np.float32),
        note=_join_notes(note, "boxes and landmarks are in the original's pixels"),
    )
