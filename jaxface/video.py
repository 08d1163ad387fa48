"""Camera sources: video files and folders of frames, decoded ahead in background threads.

A source yields ``(frame_index, frame_bgr | None, error | None)``; a bad frame is reported with its error and the
camera goes on, a camera that cannot be read any more ends with an error, and every other camera is unaffected.
"""

import math
import os
import queue
import re
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxface.images import ImageError, as_bgr_frame, read_image

IMAGE_SUFFIXES = (
    ".jpg",
    ".jpeg",
    ".png",
    ".bmp",
    ".webp",
    ".tif",
    ".tiff",
    ".pgm",
    ".ppm",
)  # images and frames

VIDEO_SUFFIXES = (
    ".mp4",
    ".avi",
    ".mov",
    ".mkv",
    ".webm",
    ".m4v",
    ".mpg",
    ".mpeg",
    ".h264",
    ".h265",
    ".hevc",
    ".ts",
)


class SourceError(ValueError):
    """A camera input cannot be opened (missing, not a video, a folder without frames...)."""


@dataclass
class SourceInfo:
    name: str  # unique camera name used for output files
    path: str
    kind: str  # "video" | "frames" | "array"
    fps: float
    num_frames: int | None
    height: int
    width: int
    note: str | None = (
        None  # something the user should know about this camera (a frame rate assumed, ...)
    )


class FrameSource:
    """Base class: ``info`` plus ``read(index) -> frame`` in order, ``close()``."""

    info: SourceInfo

    def frames(self, start: int = 0, stop: int | None = None):
        """``(index, frame | None, error | None)`` for the frames ``[start, stop)`` (``stop`` None: to the end)."""
        raise NotImplementedError

    def describe(self, index: int) -> str:
        """Where frame ``index`` (0-based) comes from, for messages."""
        return f"{self.info.path} frame {index + 1}"

    def close(self) -> None:
        pass


class VideoSource(FrameSource):
    def __init__(self, path: Path, name: str, fps_override: float | None = None):
        import cv2

        self._cv2 = cv2
        if path.exists() and not path.is_file():
            raise SourceError(
                f"{path}: not a regular file (a FIFO, socket or device); a camera is a video file or a folder of "
                "frames"
            )
        if not path.is_file():
            raise SourceError(f"{path}: no such video file")
        if path.stat().st_size == 0:
            raise SourceError(f"{path}: video file is empty")
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise SourceError(
                f"{path}: cannot be opened as a video (unknown format or corrupt file)"
            )
        ok, first = cap.read()
        if not ok or first is None:
            cap.release()
            raise SourceError(f"{path}: no frame could be decoded (corrupt or unsupported video)")
        note = None
        fps = fps_override
        if fps is None:
            fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            if not (
                math.isfinite(fps) and 0 < fps <= 1000
            ):  # containers without a usable rate say 0, nan or 90000
                note = f"{path}: the video states no usable frame rate ({fps}); 25 fps assumed (set --fps)"
                fps = 25.0
        count = cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0
        count = int(count) if math.isfinite(count) and count > 0 else None
        cap.release()
        self.path = path
        self.info = SourceInfo(
            name, str(path), "video", float(fps), count, first.shape[0], first.shape[1], note
        )

    def frames(self, start: int = 0, stop: int | None = None):
        # frame-exact without seeking: every frame before ``start`` is decoded in order (grab: no colour conversion
        # or copy), as container seeks land on key frames and raw streams (.h265) have no index to seek by
        cap = self._cv2.VideoCapture(str(self.path))
        try:
            index = 0
            while stop is None or index < stop:
                if index < start:
                    ok, frame = cap.grab(), True
                else:
                    ok, frame = cap.read()
                if not ok or frame is None:
                    if self.info.num_frames is not None and index < self.info.num_frames - 1:
                        yield (
                            index,
                            None,
                            (
                                f"{self.path}: decoding stopped at frame {index + 1} of "
                                f"{self.info.num_frames} (truncated or corrupt stream)"
                            ),
                        )
                    return
                if index >= start:
                    yield index, frame, None
                index += 1
        finally:
            cap.release()


class FrameFolderSource(FrameSource):
    def __init__(self, path: Path, name: str, fps: float | None = None):
        if not path.is_dir():
            raise SourceError(f"{path}: not a folder")
        files = sorted(
            (p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
            key=natural_key,
        )
        if not files:
            raise SourceError(f"{path}: folder holds no frames ({', '.join(IMAGE_SUFFIXES)})")
        self.files = files
        first = None
        for f in files[:10]:
            first = _imread(f)
            if first is not None:
                break
        if first is None:
            raise SourceError(f"{path}: none of the first frames can be read as an image")
        self.info = SourceInfo(
            name,
            str(path),
            "frames",
            float(fps or 25.0),
            len(files),
            first.shape[0],
            first.shape[1],
        )

    def describe(self, index: int) -> str:
        return str(self.files[index])

    def frames(self, start: int = 0, stop: int | None = None):
        for index in range(start, len(self.files) if stop is None else min(stop, len(self.files))):
            f = self.files[index]
            image, problem = _imread_or_problem(f)
            if image is None:
                yield index, None, f"{f}: unreadable frame ({problem}), skipped"
            else:
                yield index, image, None


class ArraySource(FrameSource):
    """Frames already in memory: an (F, H, W, 3) uint8 BGR array or a list of such frames."""

    def __init__(self, frames, name: str, fps: float = 25.0):
        self._frames = frames
        if len(frames) == 0:
            raise SourceError(f"{name}: no frames")
        first, problem = _array_frame(frames[0])
        if first is None:
            raise SourceError(f"{name}: frame 1 {problem}")
        self.info = SourceInfo(
            name, name, "array", float(fps), len(frames), first.shape[0], first.shape[1]
        )

    def frames(self, start: int = 0, stop: int | None = None):
        for index in range(
            start, len(self._frames) if stop is None else min(stop, len(self._frames))
        ):
            frame, problem = _array_frame(self._frames[index])
            if frame is None:
                yield index, None, f"{self.info.name}: frame {index + 1} {problem}, skipped"
            else:
                yield index, frame, None

    def describe(self, index: int) -> str:
        return f"{self.info.name} frame {index + 1}"


def _array_frame(frame):
    """(H, W, 3) uint8 BGR from an in-memory frame (grayscale and BGRA uint8 converted), or (None, the problem)."""
    frame = np.asarray(frame)
    if frame.dtype == np.uint8 and (
        frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] in (1, 4))
    ):
        frame = as_bgr_frame(frame)[0]
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8 or 0 in frame.shape:
        return None, f"is {frame.shape} {frame.dtype}, expected (H, W, 3) uint8 BGR"
    return frame, None


def natural_key(path: Path):
    """Name order with digit runs compared as numbers ('0.47.jpg' before '0.100.jpg', as frame folders mean it)."""
    import re

    return [(0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", path.name)]


def _imread(path: Path):
    """A frame as BGR uint8, or None when it cannot be read (the caller reports it and goes on)."""
    return _imread_or_problem(path)[0]


def _imread_or_problem(path: Path):
    """(BGR uint8 frame, None), or (None, what is wrong with the file). Grayscale and BGRA frames become BGR."""

    try:
        return read_image(path)[0], None
    except ImageError as exc:
        return None, str(exc).removeprefix(f"{path}: ")
    except OSError as exc:
        return None, exc.strerror or str(exc)


# Windows device names: a file called CON.csv or nul.mp4 cannot be created there
_RESERVED_NAMES = {"con", "prn", "aux", "nul"} | {
    f"{p}{i}" for p in ("com", "lpt") for i in range(10)
}
# folder names that say nothing about the camera (YouTube Faces clips are 0, 1, ...; MOTChallenge frames are img1)
_GENERIC_NAMES = {
    "img",
    "img1",
    "imgs",
    "images",
    "image",
    "frames",
    "frame",
    "video",
    "videos",
    "rgb",
}
MAX_NAME_LENGTH = 80


def safe_name(text: str) -> str:
    """A file-system-safe camera name: letters, digits, '-' and '_' (others become '_'), NFC, at most
    ``MAX_NAME_LENGTH`` characters (the end kept: it is the most specific part of a path), never a device name."""
    import unicodedata

    text = unicodedata.normalize("NFC", str(text))
    out = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in text)
    out = re.sub(r"_+", "_", out).strip("_-")
    if len(out) > MAX_NAME_LENGTH:
        out = out[-MAX_NAME_LENGTH:].strip("_-")
    if out.casefold() in _RESERVED_NAMES:
        out = f"cam_{out}"
    return out or "camera"


def check_camera_names(names: list[str], count: int) -> None:
    """Raise ValueError unless ``names`` are ``count`` unique (ignoring case), file-system-safe camera names."""
    if len(names) != count:
        raise ValueError(f"names: {len(names)} camera names given for {count} inputs")
    seen: dict[str, str] = {}
    for name in names:
        if not isinstance(name, str) or not name or safe_name(name) != name:
            suggestion = safe_name(name) if isinstance(name, str) else "camera"
            raise ValueError(
                f"names: {name!r} is not a usable camera name (letters, digits, '-' and '_' only, at most "
                f"{MAX_NAME_LENGTH} characters, not a device name); e.g. {suggestion!r}"
            )
        key = name.casefold()
        if key in seen:
            raise ValueError(
                f"names: {seen[key]!r} and {name!r} name the same output files "
                f"({name}.csv; names must differ in more than letter case)"
            )
        seen[key] = name


def _path_parts(path: str) -> list[str]:
    """The sanitised components of an input path, most specific first (the file's stem, its folder, ...)."""
    p = Path(os.path.abspath(str(path)))
    name = p.name
    if p.suffix.lower() in VIDEO_SUFFIXES + IMAGE_SUFFIXES:
        name = p.stem
    parts = [name, *(q.name for q in p.parents)]
    return [safe_name(x) for x in parts if x]


def camera_names(paths: list[str]) -> list[str]:
    """Unique, file-system-safe, meaningful camera names from input paths.

    A name is the file's stem (``clip.mp4`` -> ``clip``) or the folder's name, preceded by as many parent folders as
    it takes to make it mean something (``Aaron_Guiel/5`` -> ``Aaron_Guiel_5``, ``MOT17-02/img1`` -> ``MOT17-02_img1``)
    and to tell it apart from every other camera's name, compared without letter case (``a/cam.mp4``, ``b/cam.mp4``
    -> ``a_cam``, ``b_cam``). Paths that still collide (identical but for case) get ``_2``, ``_3``... appended, never
    equal to another camera's name.
    """
    parts = [_path_parts(p) for p in paths]

    def render(i: int, depth: int) -> str:
        return safe_name("_".join(reversed(parts[i][:depth])))

    depth = []
    for ps in parts:
        d = 1
        while d < len(ps) and (
            ps[d - 1].isdigit() or len(ps[d - 1]) < 3 or ps[d - 1].casefold() in _GENERIC_NAMES
        ):
            d += 1
        depth.append(d)
    while True:
        groups: dict[str, list[int]] = {}
        for i in range(len(parts)):
            groups.setdefault(render(i, depth[i]).casefold(), []).append(i)
        deepened = False
        for members in groups.values():
            if len(members) < 2:
                continue
            for i in members:
                if depth[i] < len(parts[i]):
                    depth[i] += 1
                    deepened = True
        if not deepened:
            break
    names = [render(i, depth[i]) for i in range(len(parts))]
    used = {n.casefold() for n in names}
    out, taken = [], set()
    for name in names:
        candidate, n = name, 1
        # a counter suffix must not produce another camera's name (cam, cam, cam_2 -> cam, cam_3, cam_2)
        while candidate.casefold() in taken or (n > 1 and candidate.casefold() in used):
            n += 1
            candidate = f"{name}_{n}"
        taken.add(candidate.casefold())
        out.append(candidate)
    return out


def open_source(item, name: str, fps: float | None = None) -> FrameSource:
    """A video file, a folder of frames, or an in-memory array of frames."""
    # an opened source passes through (a frame range of a camera: jaxface.scale.segments.RangeSource)
    if isinstance(item, FrameSource):
        return item
    if not isinstance(item, (str, Path)):
        return ArraySource(item, name, fps or 25.0)
    path = Path(item)
    if path.is_dir():
        return FrameFolderSource(path, name, fps)
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    return VideoSource(path, name, fps)


_END = object()


class CameraReader:
    """Decodes one source ahead of the consumer in a daemon thread (bounded queue, so memory stays flat).

    ``transform(frame) -> frame`` (resizing, for instance) runs in the thread too.
    """

    def __init__(self, source: FrameSource, start: int = 0, queue_size: int = 8, transform=None):
        self.source = source
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._transform = transform
        self._thread = threading.Thread(
            target=self._run, args=(start,), daemon=True, name=f"reader-{source.info.name}"
        )
        self._thread.start()
        self.finished = False

    def _run(self, start: int):
        info = self.source.info
        try:
            for index, frame, error in self.source.frames(start):
                if self._stop.is_set():
                    return
                if frame is not None and frame.shape[:2] != (info.height, info.width):
                    # the camera's size is fixed by its first frame; a frame of another size is a bad frame, skipped
                    # (resizing it would invent geometry: its boxes could not be mapped back to its own pixels)
                    error = (
                        f"{self.source.describe(index)}: frame is {frame.shape[1]}x{frame.shape[0]}, the camera's "
                        f"frames are {info.width}x{info.height} (set by its first frame); skipped"
                    )
                    frame = None
                if frame is not None and self._transform is not None:
                    frame = self._transform(frame)
                self._put((index, frame, error))
        except Exception as exc:  # a decoder crash ends this camera only
            self._put((-1, None, f"{self.source.info.path}: reading failed: {exc}"))
        finally:
            self._put(_END)

    def _put(self, item):
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def next(self):
        """The next (index, frame, error), or None once the camera has ended."""
        if self.finished:
            return None
        item = self._queue.get()
        if item is _END:
            self.finished = True
            return None
        return item

    def close(self):
        """Stop the decoder thread and wait for it, so no decoder is running when the process exits (a decoder
        thread still inside its C library while the interpreter shuts down can crash it)."""
        self._stop.set()
        while True:
            try:  # unblock a producer waiting on a full queue
                self._queue.get_nowait()
            except queue.Empty:
                break
        self._thread.join(timeout=30.0)
        if not self._thread.is_alive():
            self.source.close()
