"""The labelled footage: YouTube Faces clips, their enrolment/evaluation split, and the gallery.

Each clip folder ``youtube_faces/<person>/<clip>/`` holds the frames (320x240 JPEG) and
``<person>/<person><clip>.labeled_faces.txt`` one row per frame: ``path,_,x_center,y_center,width,height,_,_`` (the
path uses backslashes, relative to ``youtube_faces/``). The box is the named person's face, a loose square.

Split (the upstream calibration's): the first tenth of a clip (``n // 10`` frames) is for enrolment only; three of its
frames (the first, the middle and the last of that tenth) are enrolled, the remaining frames are evaluated.
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jaxface._shared import shared_path

LABEL_SUFFIX = ".labeled_faces.txt"


@dataclass
class Clip:
    """One labelled clip: frame files in label order and one box per frame (xyxy, input pixels)."""

    person: str
    clip: str
    frames: list[Path]
    boxes: np.ndarray  # (N, 4) float32 x1 y1 x2 y2

    @property
    def name(self) -> str:
        return f"{self.person}/{self.clip}"

    @property
    def enrol_span(self) -> int:
        """Frames set aside for enrolment (the first tenth, at least 3)."""
        return max(3, len(self.frames) // 10)

    @property
    def enrol_indices(self) -> list[int]:
        t = self.enrol_span
        return sorted({0, (t - 1) // 2, t - 1})

    @property
    def eval_start(self) -> int:
        return self.enrol_span

    def eval_boxes(self, max_frames: int | None = None) -> np.ndarray:
        boxes = self.boxes[self.eval_start :]
        return boxes if max_frames is None else boxes[:max_frames]

    def eval_frames(self, max_frames: int | None = None) -> np.ndarray:
        """(F, H, W, 3) uint8 BGR evaluated frames, in order."""
        paths = self.frames[self.eval_start :]
        if max_frames is not None:
            paths = paths[:max_frames]
        return np.stack([read_frame(p) for p in paths])


def read_frame(path: Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"{path}: unreadable frame")
    return image


def parse_labels(label_file: Path, root: Path) -> tuple[list[Path], np.ndarray]:
    """Frame paths and (N, 4) xyxy boxes of one ``labeled_faces.txt`` (centre/size rows -> corners)."""
    paths, boxes = [], []
    for line_no, line in enumerate(Path(label_file).read_text().splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        parts = line.split(",")
        if len(parts) < 6:
            raise ValueError(f"{label_file}:{line_no}: expected path,_,x,y,w,h,..., got {line!r}")
        rel = Path(*parts[0].replace("\\", "/").split("/"))
        xc, yc, w, h = (float(v) for v in parts[2:6])
        paths.append(root / rel)
        boxes.append((xc - w / 2, yc - h / 2, xc + w / 2, yc + h / 2))
    return paths, np.asarray(boxes, np.float32).reshape(-1, 4)


def youtube_faces_root() -> Path | None:
    return shared_path("data", "youtube_faces")


def load_clips(root: Path | None = None) -> list[Clip]:
    """Every labelled clip under ``root`` (default: the shared ``youtube_faces/``), sorted by person and clip."""
    root = Path(root) if root is not None else youtube_faces_root()
    if root is None or not root.is_dir():
        raise FileNotFoundError(
            "youtube_faces data not found (set JAXFACE_SHARED or place ../shared)"
        )
    clips = []
    for label_file in sorted(root.glob(f"*/*{LABEL_SUFFIX}")):
        person = label_file.parent.name
        clip = label_file.name[len(person) : -len(LABEL_SUFFIX)]
        paths, boxes = parse_labels(label_file, root)
        missing = [p for p in paths if not p.is_file()]
        if missing:
            raise FileNotFoundError(
                f"{label_file}: {len(missing)} labelled frames are missing, e.g. {missing[0]}"
            )
        clips.append(Clip(person, clip, paths, boxes))
    if not clips:
        raise FileNotFoundError(f"no *{LABEL_SUFFIX} files under {root}")
    return clips


@dataclass
class EnrolmentReport:
    enrolled: dict = field(default_factory=dict)  # person -> list of sources
    skipped: list = field(default_factory=list)  # (source, reason)
    distractors: dict = field(default_factory=dict)  # person -> photos enrolled from identities/

    def to_json(self) -> dict:
        return {
            "clip_frames": self.enrolled,
            "skipped": self.skipped,
            "distractor_photos": self.distractors,
        }


def _face_in_box(det, box) -> int | None:
    """Index of the detection whose centre lies in ``box`` and is nearest its centre, else None."""
    if len(det) == 0:
        return None
    centres = (det.boxes[:, :2] + det.boxes[:, 2:]) / 2
    inside = (
        (centres[:, 0] >= box[0])
        & (centres[:, 0] <= box[2])
        & (centres[:, 1] >= box[1])
        & (centres[:, 1] <= box[3])
    )
    if not inside.any():
        return None
    dist = np.linalg.norm(centres - (box[:2] + box[2:]) / 2, axis=1)
    dist[~inside] = np.inf
    return int(np.argmin(dist))


def build_gallery(
    path: Path,
    clips: list[Clip],
    detector,
    recognizer,
    *,
    distractors: bool = True,
    identities_dir: Path | None = None,
) -> tuple:
    """A new gallery at ``path``: three native enrolment frames per clip (the labelled face, detected and embedded
    exactly as the recogniser embeds any face) plus, with ``distractors``, every person of ``identities/`` (skipping
    ``unknown/``; photos with several faces enrol the largest, as ``jaxface enroll --multi-face largest``)."""
    import io

    from jaxface.commands.enroll import enroll_folder
    from jaxface.gallery import Gallery

    gallery = Gallery.create(path, recognizer.identity)
    report = EnrolmentReport()
    for clip in clips:
        idx = clip.enrol_indices
        images = [read_frame(clip.frames[i]) for i in idx]
        dets = detector.detect(images, [str(clip.frames[i]) for i in idx])
        for i, image, det in zip(idx, images, dets):
            source = str(clip.frames[i].relative_to(clip.frames[i].parents[2]))
            k = _face_in_box(det, clip.boxes[i])
            if k is None:
                report.skipped.append((source, "no detected face inside the labelled box"))
                continue
            emb = recognizer.embed_image(image, det.landmarks[k : k + 1])[0]
            gallery.add_photo(
                clip.person, emb, source, box=det.boxes[k], det_score=float(det.scores[k])
            )
            report.enrolled.setdefault(clip.person, []).append(source)
    if distractors:
        identities_dir = identities_dir or shared_path("data", "identities")
        if identities_dir is None:
            raise FileNotFoundError("identities/ not found in the shared folder")
        result = enroll_folder(
            Path(identities_dir),
            gallery,
            detector,
            recognizer,
            multi_face="largest",
            out=io.StringIO(),
        )
        report.distractors = {k: len(v) for k, v in result.enrolled.items()}
        report.skipped.extend((str(p), r) for p, r in getattr(result, "skipped", []))
    return gallery, report
