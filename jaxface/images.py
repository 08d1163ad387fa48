"""Image files and image arrays: everything that reads, checks or decodes a photo or a frame folder's image.

Owns the header parser (:func:`image_header`: format and size of a PNG, JPEG, BMP, GIF, WebP, TIFF or PNM file from
its first bytes, without decoding), the pixel and file-size bounds a photo is held to, the bounded decode
(:func:`load_photo` / :func:`read_image`, JPEGs at 1/2-1/8 size by libjpeg's scaled decode) and the check of an
image array (:func:`as_bgr_frame`: (H, W, 3) uint8 BGR). Detection (:mod:`jaxface.detector`) takes the arrays this
module gives; the report's check of stored thumbnails uses its header parser.
"""

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np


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
