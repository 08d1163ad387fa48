"""MOTChallenge text files: reading detections, padding them into batches, writing track results.

Host-side numpy only (nothing here is jitted). Box conventions:

* MOTChallenge rows store ``left, top, width, height`` in pixels.
* Everything returned by this module uses ``xyxy``: ``x1 = left``, ``y1 = top``, ``x2 = left +
  width``, ``y2 = top + height`` (float64, exactly as the reference SORT forms them).

Bad input treatment (documented in ``docs/tracking.md``):

* file-level problems (missing or unreadable file, not text, no usable row at all) raise
  :class:`MotFormatError`, whose message names the file and the problem;
* row-level problems are skipped and counted per reason in :class:`RowIssues` (with the first few
  line numbers), or raise in ``strict`` mode: ``unparsable`` (fewer than 7 fields or a non-numeric
  field), ``bad_frame`` (frame number not an integer in ``[1, max_frame]``), ``non_finite`` (NaN or
  inf in left/top/width/height) and ``non_positive_size`` (width or height <= 0);
* rows whose frame numbers go backwards are kept, sorted by frame (stable, so the order within a
  frame is kept) and counted as ``out_of_order``; frames without any row are run as empty frames,
  exactly as the reference SORT does, and counted as ``empty_frames``.
"""

import dataclasses
import math
import os
from collections.abc import Sequence

import numpy as np

# Row problems that cause a row to be skipped (or the file to fail in strict mode).
SKIP_REASONS = ("unparsable", "bad_frame", "non_finite", "non_positive_size")
# A frame number above this is treated as corrupt: it would make the padded batch absurdly long.
DEFAULT_MAX_FRAME = 1_000_000
# How many offending line numbers are kept per reason for the report.
_MAX_EXAMPLES = 5


class MotFormatError(ValueError):
    """A MOTChallenge file that cannot be used at all; the message names the file and problem."""


@dataclasses.dataclass
class RowIssues:
    """Per-file counts of rows skipped (by reason) and of tolerated irregularities."""

    skipped: dict[str, int] = dataclasses.field(
        default_factory=lambda: {reason: 0 for reason in SKIP_REASONS}
    )
    examples: dict[str, list[int]] = dataclasses.field(
        default_factory=lambda: {reason: [] for reason in SKIP_REASONS}
    )
    out_of_order: int = 0
    empty_frames: int = 0

    @property
    def num_skipped(self) -> int:
        return sum(self.skipped.values())

    def add(self, reason: str, line_number: int) -> None:
        self.skipped[reason] += 1
        if len(self.examples[reason]) < _MAX_EXAMPLES:
            self.examples[reason].append(line_number)

    def describe(self) -> str:
        """One line for a report.

        E.g. ``skipped 2 rows (non_finite: 2 at lines 4, 9); 3 frames without detections (...)``.
        """
        parts = []
        if self.num_skipped:
            reasons = ", ".join(
                f"{reason}: {count} at lines {', '.join(map(str, self.examples[reason]))}"
                + ("..." if count > len(self.examples[reason]) else "")
                for reason, count in self.skipped.items()
                if count
            )
            parts.append(f"skipped {self.num_skipped} rows ({reasons})")
        if self.out_of_order:
            parts.append(f"{self.out_of_order} rows out of frame order (sorted by frame)")
        if self.empty_frames:
            parts.append(f"{self.empty_frames} frames without detections (run as empty frames)")
        return "; ".join(parts) if parts else "no problems"


@dataclasses.dataclass(frozen=True)
class DetectionSequence:
    """The usable detections of one MOTChallenge ``det.txt``.

    Attributes: path: the file read. frames: (N,) int64 frame numbers (1-based), sorted ascending.
        boxes_xyxy: (N, 4) float64 ``x1, y1, x2, y2`` pixels (``x2 = left + width``). scores: (N,)
        float64 detection scores (carried, not used by SORT). num_frames: the last frame number that
        has a detection; the tracker runs frames 1..num_frames. issues: rows skipped and
        irregularities tolerated.
    """

    path: str
    frames: np.ndarray
    boxes_xyxy: np.ndarray
    scores: np.ndarray
    num_frames: int
    issues: RowIssues

    @property
    def max_detections_per_frame(self) -> int:
        return int(np.bincount(self.frames).max()) if len(self.frames) else 0


def _parse_float(text: str) -> float:
    return float(text)  # raises ValueError on non-numeric text; accepts nan/inf (checked later)


def read_detections(
    path: str | os.PathLike, *, strict: bool = False, max_frame: int = DEFAULT_MAX_FRAME
) -> DetectionSequence:
    """Read a MOTChallenge detection file (``frame, id, left, top, width, height, score, ...``).

    Fields may be separated by commas and/or whitespace; blank lines are ignored.

    Args:
        path: the ``det.txt`` file.
        strict: raise on the first bad row instead of skipping and counting it.
        max_frame: frame numbers above this count as ``bad_frame``.

    Returns:
        A :class:`DetectionSequence` (rows sorted by frame, original order kept within a frame).

    Raises:
        MotFormatError: the file is missing or unreadable, is not text, has no usable row, or
            (``strict``) has a bad row. The message names the file and the problem.
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as handle:
            raw = handle.read()
    except OSError as error:
        raise MotFormatError(
            f"{path}: cannot read detection file ({error.strerror or error})"
        ) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        raise MotFormatError(
            f"{path}: expected a UTF-8 text file of comma-separated numbers, received binary data "
            f"(undecodable byte at offset {error.start})"
        ) from None

    issues = RowIssues()
    frames: list[int] = []
    values: list[tuple[float, float, float, float, float]] = []
    for line_number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        fields = stripped.replace(",", " ").split()
        reason = None
        if len(fields) < 7:
            reason = "unparsable"
        else:
            try:
                frame_value, left, top, width, height, score = (
                    _parse_float(fields[index]) for index in (0, 2, 3, 4, 5, 6)
                )
            except ValueError:
                reason = "unparsable"
        if reason is None:
            if not (
                math.isfinite(frame_value)
                and frame_value == int(frame_value)
                and 1 <= frame_value <= max_frame
            ):
                reason = "bad_frame"
            elif not all(math.isfinite(v) for v in (left, top, width, height)):
                reason = "non_finite"
            elif not (width > 0 and height > 0):
                reason = "non_positive_size"
        if reason is not None:
            if strict:
                raise MotFormatError(
                    f"{path}:{line_number}: bad detection row ({reason}): expected "
                    f"'frame,id,left,top,width,height,score,...' with an integer frame in "
                    f"[1, {max_frame}], "
                    f"finite coordinates and positive width/height; received {stripped[:80]!r}"
                )
            issues.add(reason, line_number)
            continue
        frames.append(int(frame_value))
        values.append((left, top, width, height, score))

    if not frames:
        if issues.num_skipped:
            raise MotFormatError(f"{path}: no usable detection row; {issues.describe()}")
        raise MotFormatError(f"{path}: empty detection file (no rows)")

    frame_array = np.asarray(frames, dtype=np.int64)
    value_array = np.asarray(values, dtype=np.float64)
    issues.out_of_order = int(np.sum(np.diff(frame_array) < 0))
    order = np.argsort(frame_array, kind="stable")
    frame_array = frame_array[order]
    value_array = value_array[order]
    left, top, width, height, score = value_array.T
    boxes_xyxy = np.stack([left, top, left + width, top + height], axis=1)
    num_frames = int(frame_array[-1])
    issues.empty_frames = num_frames - len(np.unique(frame_array))
    return DetectionSequence(
        path=path,
        frames=frame_array,
        boxes_xyxy=boxes_xyxy,
        scores=score.copy(),
        num_frames=num_frames,
        issues=issues,
    )


def pad_sequences(
    sequences: Sequence[DetectionSequence],
    max_detections: int,
    num_frames: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lay several sequences out as one padded batch of parallel streams.

    Frame ``f`` (1-based) of stream ``s`` goes to index ``[f - 1, s]``; rows keep their order within
    a frame. Streams shorter than the batch get empty (all invalid) trailing frames.

    Args:
        sequences: S sequences.
        max_detections: D, detection slots per frame; must be at least every sequence's
            ``max_detections_per_frame``.
        num_frames: F, defaults to the longest sequence.

    Returns:
        ``boxes_xyxy`` (F, S, D, 4) float64, ``scores`` (F, S, D) float64, ``valid`` (F, S, D) bool.

    Raises:
        ValueError: a frame holds more than ``max_detections`` rows (names the file and frame).
    """
    if num_frames is None:
        num_frames = max((sequence.num_frames for sequence in sequences), default=0)
    num_streams = len(sequences)
    boxes = np.zeros((num_frames, num_streams, max_detections, 4), dtype=np.float64)
    scores = np.zeros((num_frames, num_streams, max_detections), dtype=np.float64)
    valid = np.zeros((num_frames, num_streams, max_detections), dtype=bool)
    for stream, sequence in enumerate(sequences):
        keep = sequence.frames <= num_frames
        frames = sequence.frames[keep]
        if len(frames) == 0:
            continue
        # Position of every row within its frame: rank among the rows of the same frame.
        starts = np.searchsorted(frames, frames, side="left")
        slot = np.arange(len(frames)) - starts
        if slot.max() >= max_detections:
            worst = int(frames[np.argmax(slot)])
            raise ValueError(
                f"{sequence.path}: frame {worst} has {int(slot.max()) + 1} detections; "
                "expected at most "
                f"max_detections={max_detections}"
            )
        boxes[frames - 1, stream, slot] = sequence.boxes_xyxy[keep]
        scores[frames - 1, stream, slot] = sequence.scores[keep]
        valid[frames - 1, stream, slot] = True
    return boxes, scores, valid


def format_track_rows(frames: np.ndarray, ids: np.ndarray, boxes_xyxy: np.ndarray) -> str:
    """MOTChallenge result text: ``frame,id,left,top,width,height,1,-1,-1,-1`` with two decimals.

    Args: frames: (N,) 1-based frame numbers. ids: (N,) track ids. boxes_xyxy: (N, 4) boxes; width
        and height are written as ``x2 - x1`` and ``y2 - y1`` in float64, as the reference SORT
        forms them.
    """
    boxes = np.asarray(boxes_xyxy, dtype=np.float64)
    lines = [
        f"{int(frame)},{int(track_id)},{x1:.2f},{y1:.2f},{x2 - x1:.2f},{y2 - y1:.2f},1,-1,-1,-1\n"
        for frame, track_id, (x1, y1, x2, y2) in zip(frames, ids, boxes, strict=True)
    ]
    return "".join(lines)


def write_tracks(
    path: str | os.PathLike, frames: np.ndarray, ids: np.ndarray, boxes_xyxy: np.ndarray
) -> None:
    """Write a MOTChallenge result file (see :func:`format_track_rows`)."""
    with open(path, "w", encoding="utf-8") as handle:
        handle.write(format_track_rows(frames, ids, boxes_xyxy))


def read_mot_rows(path: str | os.PathLike, min_columns: int = 6) -> np.ndarray:
    """Read a clean MOTChallenge file (results or ``gt.txt``) as a float64 array (N, columns).

    For evaluation and parity checks; unlike :func:`read_detections` it does not tolerate bad rows.

    Raises:
        MotFormatError: unreadable file, non-numeric field or fewer than ``min_columns`` fields.
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as handle:
            lines = [line.replace(",", " ").split() for line in handle if line.strip()]
    except (OSError, UnicodeDecodeError) as error:
        raise MotFormatError(f"{path}: cannot read MOT file ({error})") from None
    if not lines:
        return np.zeros((0, min_columns), dtype=np.float64)
    width = min(len(fields) for fields in lines)
    if width < min_columns:
        raise MotFormatError(
            f"{path}: expected at least {min_columns} fields per row, received {width}"
        )
    try:
        return np.asarray(
            [[float(v) for v in fields[:width]] for fields in lines], dtype=np.float64
        )
    except ValueError as error:
        raise MotFormatError(f"{path}: non-numeric field ({error})") from None
