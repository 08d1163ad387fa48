"""Stitching track sets of consecutive time segments of one stream into one set with consistent ids.

A long stream is cut into segments that are tracked independently; segment ``k`` starts decoding ``overlap``
frames before the frames it contributes (its *own* frames), so that its tracks are born and confirmed by the time
its own frames begin. Those warm-up frames are also the last frames of segment ``k - 1``: both segments saw them, and
the tracks are matched there.

Pure numpy, no JAX and no state: used by the job (``jaxface.scale.segments``) and by the MOT evaluation
(``experiments/eval_segments.py``).

* :func:`stitch_tracks`: which track of the later segment continues which track of the earlier one. For every pair
  (earlier track ``a``, later track ``b``) the score is the sum of ``IoU(a, b)`` over the window's frames where both
  have a row and the IoU is at least ``iou_threshold`` (0.5); pairs with fewer than ``min_frames`` such frames are
  never joined. Pairs are joined greedily, highest score first (ties: more matched frames, then the earlier
  segment's track seen last, then the smaller ids), each track at most once: the pair that followed the same object
  longest wins, and the result does not depend on the order of the rows.
* :func:`chain_parts`: the merged ids of all segments of one stream. The first segment keeps its ids (a stream of
  one segment is unchanged); a later segment's track continuing an earlier track takes that track's merged id, any
  other track a new id (one more than the largest id so far, in order of its first own frame, then its own id).
  A missing segment (``None``: it failed) breaks the chain: the next segment's tracks all get new ids.
"""

from dataclasses import dataclass, field

import numpy as np

IOU_THRESHOLD = 0.5
MIN_FRAMES = 2


@dataclass(frozen=True)
class TrackRows:
    """The reported rows of one segment: ``frames`` (N,) int, ``ids`` (N,) int, ``boxes`` (N, 4) ``x1 y1 x2 y2``."""

    frames: np.ndarray
    ids: np.ndarray
    boxes: np.ndarray

    @classmethod
    def of(cls, frames, ids, boxes) -> "TrackRows":
        frames = np.asarray(frames, np.int64).reshape(-1)
        ids = np.asarray(ids, np.int64).reshape(-1)
        boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
        if not len(frames) == len(ids) == len(boxes):
            raise ValueError(
                f"TrackRows: {len(frames)} frames, {len(ids)} ids and {len(boxes)} boxes; expected one each per row"
            )
        return cls(frames, ids, boxes)

    def within(self, lo: int, hi: int | None) -> "TrackRows":
        """The rows with ``lo <= frame < hi`` (``hi`` None: no upper bound)."""
        keep = self.frames >= lo
        if hi is not None:
            keep &= self.frames < hi
        return TrackRows(self.frames[keep], self.ids[keep], self.boxes[keep])


@dataclass(frozen=True)
class StitchResult:
    mapping: dict  # later id -> earlier id (one to one)
    matched_frames: dict  # later id -> frames where the pair overlapped with IoU >= the threshold
    unmatched_earlier: tuple  # earlier ids with rows in the window that no later track continues
    unmatched_later: tuple  # later ids with rows in the window that continue no earlier track


def iou_xyxy(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4), (M, 4) boxes ``x1 y1 x2 y2`` -> (N, M) IoU (0 where the union is empty)."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    iw = np.clip(
        np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None
    )
    ih = np.clip(
        np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None
    )
    inter = iw * ih
    area_a = np.clip(a[:, 2] - a[:, 0], 0, None) * np.clip(a[:, 3] - a[:, 1], 0, None)
    area_b = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def stitch_tracks(
    earlier: TrackRows,
    later: TrackRows,
    window: tuple[int, int],
    *,
    iou_threshold: float = IOU_THRESHOLD,
    min_frames: int = MIN_FRAMES,
) -> StitchResult:
    """Match the tracks of two segments over the frames ``window = (lo, hi)`` that both processed (rows outside
    it are ignored). Returns the one-to-one mapping later id -> earlier id and what stayed unmatched."""
    if not 0.0 < iou_threshold <= 1.0:
        raise ValueError(f"iou_threshold must be in (0, 1], got {iou_threshold!r}")
    if isinstance(min_frames, bool) or not isinstance(min_frames, int) or min_frames < 1:
        raise ValueError(f"min_frames must be an integer >= 1, got {min_frames!r}")
    lo, hi = window
    a, b = earlier.within(lo, hi), later.within(lo, hi)
    score: dict[tuple[int, int], float] = {}
    count: dict[tuple[int, int], int] = {}
    last_seen: dict[int, int] = {}
    for i, f in zip(a.ids.tolist(), a.frames.tolist()):
        last_seen[i] = max(last_seen.get(i, f), f)
    for f in np.intersect1d(a.frames, b.frames).tolist():
        ia, ib = np.flatnonzero(a.frames == f), np.flatnonzero(b.frames == f)
        iou = iou_xyxy(a.boxes[ia], b.boxes[ib])
        for r, c in zip(*np.nonzero(iou >= iou_threshold)):
            key = (int(a.ids[ia[r]]), int(b.ids[ib[c]]))
            score[key] = score.get(key, 0.0) + float(iou[r, c])
            count[key] = count.get(key, 0) + 1
    pairs = sorted(
        (k for k in score if count[k] >= min_frames),
        key=lambda k: (-score[k], -count[k], -last_seen.get(k[0], 0), k[0], k[1]),
    )
    mapping, matched, used = {}, {}, set()
    for ea, lb in pairs:
        if ea in used or lb in mapping:
            continue
        mapping[lb] = ea
        matched[lb] = count[(ea, lb)]
        used.add(ea)
    return StitchResult(
        mapping,
        matched,
        tuple(sorted(set(a.ids.tolist()) - used)),
        tuple(sorted(set(b.ids.tolist()) - set(mapping))),
    )


@dataclass(frozen=True)
class Part:
    """One segment of a stream for :func:`chain_parts`: its rows, the first frame it processed (``start``) and the
    frames it contributes ``[own_start, own_stop)`` (``own_stop`` None: to the end). Frame numbers in any one
    convention (0- or 1-based), the same for all parts."""

    rows: TrackRows
    start: int
    own_start: int
    own_stop: int | None


@dataclass
class Chain:
    id_maps: list  # per part: {segment id: merged id} (None for a missing part)
    stitches: list  # per part: the StitchResult with the part before it (None for the first or after a gap)
    boundaries: list = field(
        default_factory=list
    )  # per boundary: what happened there (for reports)


def chain_parts(
    parts: list,
    *,
    iou_threshold: float = IOU_THRESHOLD,
    min_frames: int = MIN_FRAMES,
) -> Chain:
    """Merged ids for the consecutive segments ``parts`` of one stream (``None`` for a segment that is missing).

    A part's tracks are matched against the previous part over ``[part.start, part.own_start)``; the previous part
    must have processed those frames (its ``own_stop`` is this part's ``own_start``)."""
    id_maps: list = []
    stitches: list = []
    boundaries: list = []
    next_id = 1
    prev: Part | None = None
    prev_map: dict | None = None
    for k, part in enumerate(parts):
        if part is None:
            id_maps.append(None)
            stitches.append(None)
            prev, prev_map = None, None
            continue
        own = part.rows.within(part.own_start, part.own_stop)
        mapping: dict[int, int] = {}
        result = None
        if prev is None and k == 0:
            mapping = {i: i for i in np.unique(own.ids).tolist()}
        else:
            if prev is not None:
                if prev.own_stop != part.own_start:
                    raise ValueError(
                        f"part {k}: its own frames start at {part.own_start}, the part before it ends at "
                        f"{prev.own_stop}; consecutive parts must be contiguous"
                    )
                result = stitch_tracks(
                    prev.rows,
                    part.rows,
                    (part.start, part.own_start),
                    iou_threshold=iou_threshold,
                    min_frames=min_frames,
                )
                mapping = {
                    later: prev_map[earlier]
                    for later, earlier in result.mapping.items()
                    if earlier in prev_map
                }
            first: dict[int, int] = {}
            for i, f in zip(own.ids.tolist(), own.frames.tolist()):
                first[i] = min(first.get(i, f), f)
            for i in sorted((i for i in first if i not in mapping), key=lambda i: (first[i], i)):
                mapping[i] = next_id
                next_id += 1
            # continued tracks alive at the boundary: the ones whose ids carry over
            boundaries.append(
                {
                    "part": k,
                    "frame": part.own_start,
                    "continued": 0 if result is None else len(result.mapping),
                    "ended": None if result is None else len(result.unmatched_earlier),
                    "new": sum(1 for i in first if result is None or i not in result.mapping),
                    "after_gap": prev is None,
                }
            )
        if mapping:
            next_id = max(next_id, max(mapping.values()) + 1)
        id_maps.append(mapping)
        stitches.append(result)
        prev, prev_map = part, mapping
    return Chain(id_maps, stitches, boundaries)


def merge_rows(parts: list, chain: Chain) -> TrackRows:
    """The merged rows of a stream: every part's own rows, ids through ``chain``, in part order."""
    frames, ids, boxes = [], [], []
    for part, mapping in zip(parts, chain.id_maps):
        if part is None:
            continue
        own = part.rows.within(part.own_start, part.own_stop)
        frames.append(own.frames)
        ids.append(np.array([mapping[i] for i in own.ids.tolist()], np.int64))
        boxes.append(own.boxes)
    if not frames:
        return TrackRows.of([], [], np.zeros((0, 4)))
    return TrackRows.of(np.concatenate(frames), np.concatenate(ids), np.concatenate(boxes))


def compare_tracks(
    reference: TrackRows,
    other: TrackRows,
    *,
    iou_threshold: float = IOU_THRESHOLD,
    reference_labels=None,
    other_labels=None,
) -> dict:
    """How ``other`` (e.g. a stitched run) differs from ``reference`` (one run of the whole stream): rows matched
    per frame one to one by IoU (greedy, best first, at least ``iou_threshold``), then the ids compared through the
    matched rows.

    Returns ``rows`` (both), ``matched``, ``only_reference`` / ``only_other`` (unmatched rows, with their
    ``frames``), ``max_box_deviation`` (px, over matched rows), ``id_splits`` (reference ids whose rows carry more
    than one id in ``other``: each extra id is one id switch that ``other`` added) and ``id_joins`` (ids of
    ``other`` covering more than one reference id); with ``reference_labels`` and ``other_labels`` (one per row:
    names) also ``label_differences``, the matched rows whose labels differ, with their frames."""
    matched_pairs: dict[tuple[int, int], int] = {}
    only_ref, only_other, label_diffs = [], [], []
    deviation = 0.0
    frames = np.union1d(reference.frames, other.frames)
    for f in frames.tolist():
        ia, ib = np.flatnonzero(reference.frames == f), np.flatnonzero(other.frames == f)
        iou = iou_xyxy(reference.boxes[ia], other.boxes[ib])
        used_a, used_b = set(), set()
        order = np.argsort(-iou, axis=None, kind="stable")
        for flat in order.tolist():
            r, c = divmod(flat, max(len(ib), 1))
            if not len(ib) or iou[r, c] < iou_threshold:
                break
            if r in used_a or c in used_b:
                continue
            used_a.add(r)
            used_b.add(c)
            key = (int(reference.ids[ia[r]]), int(other.ids[ib[c]]))
            matched_pairs[key] = matched_pairs.get(key, 0) + 1
            if reference_labels is not None and other_labels is not None:
                if reference_labels[ia[r]] != other_labels[ib[c]]:
                    label_diffs.append(f)
            deviation = max(
                deviation, float(np.abs(reference.boxes[ia[r]] - other.boxes[ib[c]]).max())
            )
        only_ref += [f] * (len(ia) - len(used_a))
        only_other += [f] * (len(ib) - len(used_b))
    per_ref: dict[int, set] = {}
    per_other: dict[int, set] = {}
    for a, b in matched_pairs:
        per_ref.setdefault(a, set()).add(b)
        per_other.setdefault(b, set()).add(a)
    splits = {a: sorted(v) for a, v in per_ref.items() if len(v) > 1}
    joins = {b: sorted(v) for b, v in per_other.items() if len(v) > 1}
    return {
        "rows": [len(reference.frames), len(other.frames)],
        "matched": int(sum(matched_pairs.values())),
        "only_reference": len(only_ref),
        "only_other": len(only_other),
        "only_reference_frames": sorted(set(only_ref)),
        "only_other_frames": sorted(set(only_other)),
        "max_box_deviation": round(deviation, 4),
        "id_splits": splits,
        "id_joins": joins,
        "added_id_switches": int(sum(len(v) - 1 for v in splits.values())),
        "label_differences": len(label_diffs),
        "label_difference_frames": sorted(set(label_diffs)),
    }
