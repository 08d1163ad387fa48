"""Camera sources: video files and folders of frames, decoded ahead in background threads.

A source yields ``(frame_index, frame_bgr | None, error | None)``; a bad frame is reported with its error and the
camera goes on, a camera that cannot be read any more ends with an error, and every other camera is unaffected.
"""

import queue
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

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


class FrameSource:
    """Base class: ``info`` plus ``read(index) -> frame`` in order, ``close()``."""

    info: SourceInfo

    def frames(self, start: int = 0):
        raise NotImplementedError

    def close(self) -> None:
        pass


class VideoSource(FrameSource):
    def __init__(self, path: Path, name: str, fps_override: float | None = None):
        import cv2

        self._cv2 = cv2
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
        fps = fps_override or cap.get(cv2.CAP_PROP_FPS) or 25.0
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0) or None
        cap.release()
        self.path = path
        self.info = SourceInfo(
            name, str(path), "video", float(fps), count, first.shape[0], first.shape[1]
        )

    def frames(self, start: int = 0):
        cap = self._cv2.VideoCapture(str(self.path))
        try:
            index = 0
            while True:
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

    def frames(self, start: int = 0):
        for index in range(start, len(self.files)):
            f = self.files[index]
            image = _imread(f)
            if image is None:
                yield index, None, f"{f}: unreadable frame, skipped"
            else:
                yield index, image, None


class ArraySource(FrameSource):
    """Frames already in memory: an (F, H, W, 3) uint8 BGR array or a list of such frames."""

    def __init__(self, frames, name: str, fps: float = 25.0):
        self._frames = frames
        if len(frames) == 0:
            raise SourceError(f"{name}: no frames")
        first = np.asarray(frames[0])
        if first.ndim != 3 or first.shape[2] != 3:
            raise SourceError(f"{name}: frames must be (H, W, 3) BGR, got {first.shape}")
        self.info = SourceInfo(
            name, name, "array", float(fps), len(frames), first.shape[0], first.shape[1]
        )

    def frames(self, start: int = 0):
        for index in range(start, len(self._frames)):
            frame = np.asarray(self._frames[index])
            if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
                yield (
                    index,
                    None,
                    f"{self.info.name}: frame {index + 1} is {frame.shape} {frame.dtype}, expected (H, W, 3) uint8",
                )
            else:
                yield index, frame, None


def natural_key(path: Path):
    """Name order with digit runs compared as numbers ('0.47.jpg' before '0.100.jpg', as frame folders mean it)."""
    import re

    return [(0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", path.name)]


def _imread(path: Path):
    """A frame as BGR uint8, or None when it cannot be read (the caller reports it and goes on)."""
    from jaxface.detector import ImageError, read_image

    try:
        return read_image(path)[0]
    except (ImageError, OSError):
        return None


def camera_names(paths: list[str]) -> list[str]:
    """Unique, file-system-safe camera names from input paths (stem, made unique with a counter)."""
    names, seen = [], {}
    for p in paths:
        path = Path(str(p))
        stem = path.name.split(".")[0] if path.suffix else path.name
        stem = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in stem) or "camera"
        n = seen.get(stem, 0)
        seen[stem] = n + 1
        names.append(stem if n == 0 else f"{stem}_{n + 1}")
    return names


def open_source(item, name: str, fps: float | None = None) -> FrameSource:
    """A video file, a folder of frames, or an in-memory array of frames."""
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
        try:
            for index, frame, error in self.source.frames(start):
                if self._stop.is_set():
                    return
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
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.source.close()
