"""MOT metrics (MOTA, IDF1, identity switches) and tracker-parity checks for MOTChallenge files.

Public: :func:`evaluate` (scores tracker rows against ground truth), :func:`compare_to_reference` (parity of two
result files up to a relabelling of ids), :func:`clean_ground_truth` and ``IOU_THRESHOLD``. NumPy and SciPy only;
no JAX and nothing of jaxface (docs/tracking.md, "Scoring").

Written from the published definitions, no py-motmetrics:

* CLEAR-MOT (Bernardin and Stiefelhagen 2008): per frame, a ground-truth object and a hypothesis can
  be matched when their IoU is at least 0.5. Correspondences of the previous frames are kept while
  still allowed (continuity preference); the remaining objects and hypotheses are matched by a
  Hungarian assignment on ``1 - IoU``. An identity switch is counted when an object is matched to a
  hypothesis other than the one it was last matched to. ``MOTA = 1 - (FN + FP + IDSW) / GT``,
  ``MOTP`` is the mean ``1 - IoU`` of the matches.
* IDF1 (Ristani et al. 2016): one global bipartite matching between ground-truth and hypothesis
  trajectories that maximises the number of frames where matched trajectories overlap with
  IoU >= 0.5 (IDTP); ``IDF1 = 2 IDTP / (GT detections + hypothesis detections)``.

Ground-truth rows with a zero in the 7th column (MOT16+ "ignore" flag) are dropped; MOT15 has none.

Usage::

    python -m tracking.metrics --gt SEQ/gt.txt RESULT.txt [RESULT2.txt ...]
    python -m tracking.metrics --reference SEQ/reference_sort.txt RESULT.txt
"""

import argparse
import json
import sys

import numpy as np
from scipy.optimize import linear_sum_assignment

from tracking.motio import read_mot_rows

__all__ = ["IOU_THRESHOLD", "clean_ground_truth", "compare_to_reference", "evaluate"]

IOU_THRESHOLD = 0.5


def _iou_ltwh(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4), (M, 4) ``left, top, width, height`` -> (N, M) IoU."""
    a_x2, a_y2 = a[:, 0] + a[:, 2], a[:, 1] + a[:, 3]
    b_x2, b_y2 = b[:, 0] + b[:, 2], b[:, 1] + b[:, 3]
    inter_w = np.maximum(
        0.0, np.minimum(a_x2[:, None], b_x2[None]) - np.maximum(a[:, None, 0], b[None, :, 0])
    )
    inter_h = np.maximum(
        0.0, np.minimum(a_y2[:, None], b_y2[None]) - np.maximum(a[:, None, 1], b[None, :, 1])
    )
    inter = inter_w * inter_h
    union = (a[:, 2] * a[:, 3])[:, None] + (b[:, 2] * b[:, 3])[None] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def _by_frame(rows: np.ndarray) -> dict[int, np.ndarray]:
    frames = rows[:, 0].astype(np.int64)
    order = np.argsort(frames, kind="stable")
    rows, frames = rows[order], frames[order]
    bounds = np.flatnonzero(np.diff(frames)) + 1
    return {int(chunk[0, 0]): chunk for chunk in np.split(rows, bounds) if len(chunk)}


def clean_ground_truth(gt_rows: np.ndarray) -> np.ndarray:
    """Drop ground-truth rows flagged 0 in the 7th column (ignore regions of MOT16+)."""
    if gt_rows.shape[1] >= 7:
        gt_rows = gt_rows[gt_rows[:, 6] != 0]
    return gt_rows


def evaluate(
    gt_rows: np.ndarray, hyp_rows: np.ndarray, iou_threshold: float = IOU_THRESHOLD
) -> dict:
    """CLEAR-MOT and identity metrics of one sequence.

    Args:
        gt_rows: (N, >=6) ``frame, id, left, top, width, height, ...`` ground truth.
        hyp_rows: (M, >=6) tracker output in the same layout.
        iou_threshold: minimum IoU of a correspondence (0.5, the MOTChallenge value).

    Returns:
        dict with ``num_gt``, ``num_hyp``, ``tp``, ``fp``, ``fn``, ``idsw``, ``mota``, ``motp``,
        ``idtp``, ``idfp``, ``idfn``, ``idp``, ``idr``, ``idf1``, ``num_gt_ids``, ``num_hyp_ids``.
    """
    gt_rows = clean_ground_truth(gt_rows)
    gt_frames, hyp_frames = _by_frame(gt_rows), _by_frame(hyp_rows)
    frames = sorted(set(gt_frames) | set(hyp_frames))
    empty = np.zeros((0, max(gt_rows.shape[1], hyp_rows.shape[1], 6)))
    last_match: dict[int, int] = {}
    tp = fp = fn = idsw = 0
    overlap_sum = 0.0
    gt_ids = np.unique(gt_rows[:, 1]).astype(np.int64)
    hyp_ids = np.unique(hyp_rows[:, 1]).astype(np.int64)
    gt_index = {int(i): k for k, i in enumerate(gt_ids)}
    hyp_index = {int(i): k for k, i in enumerate(hyp_ids)}
    pair_frames = np.zeros((len(gt_ids), len(hyp_ids)), dtype=np.int64)
    for frame in frames:
        gt = gt_frames.get(frame, empty)
        hyp = hyp_frames.get(frame, empty)
        g_ids = gt[:, 1].astype(np.int64)
        h_ids = hyp[:, 1].astype(np.int64)
        iou = (
            _iou_ltwh(gt[:, 2:6], hyp[:, 2:6])
            if len(gt) and len(hyp)
            else np.zeros((len(gt), len(hyp)))
        )
        allowed = iou >= iou_threshold
        # IDF1 counts every allowed pair, independently of the per-frame matching.
        for gi, hj in zip(*np.nonzero(allowed), strict=True):
            pair_frames[gt_index[int(g_ids[gi])], hyp_index[int(h_ids[hj])]] += 1
        matches: list[tuple[int, int]] = []
        gt_free = np.ones(len(gt), bool)
        hyp_free = np.ones(len(hyp), bool)
        # 1. Continuity: keep last correspondences that are still allowed.
        h_pos = {int(h): j for j, h in enumerate(h_ids)}
        for gi, g in enumerate(g_ids):
            h = last_match.get(int(g))
            j = h_pos.get(h) if h is not None else None
            if j is not None and hyp_free[j] and allowed[gi, j]:
                matches.append((gi, j))
                gt_free[gi] = hyp_free[j] = False
        # 2. Hungarian on the rest (cost 1 - IoU; disallowed pairs cannot be chosen).
        rest_g, rest_h = np.flatnonzero(gt_free), np.flatnonzero(hyp_free)
        if len(rest_g) and len(rest_h):
            sub_allowed = allowed[np.ix_(rest_g, rest_h)]
            cost = np.where(sub_allowed, 1.0 - iou[np.ix_(rest_g, rest_h)], 1e6)
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols, strict=True):
                if sub_allowed[r, c]:
                    gi, j = int(rest_g[r]), int(rest_h[c])
                    previous = last_match.get(int(g_ids[gi]))
                    if previous is not None and previous != int(h_ids[j]):
                        idsw += 1
                    matches.append((gi, j))
                    gt_free[gi] = hyp_free[j] = False
        for gi, j in matches:
            last_match[int(g_ids[gi])] = int(h_ids[j])
            overlap_sum += 1.0 - iou[gi, j]
        tp += len(matches)
        fn += int(gt_free.sum())
        fp += int(hyp_free.sum())
    num_gt, num_hyp = len(gt_rows), len(hyp_rows)
    if pair_frames.size:
        rows, cols = linear_sum_assignment(-pair_frames)
        idtp = int(pair_frames[rows, cols].sum())
    else:
        idtp = 0
    idfp, idfn = num_hyp - idtp, num_gt - idtp
    return {
        "num_gt": num_gt,
        "num_hyp": num_hyp,
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "idsw": idsw,
        "mota": 1.0 - (fn + fp + idsw) / num_gt if num_gt else float("nan"),
        "motp": overlap_sum / tp if tp else float("nan"),
        "idtp": idtp,
        "idfp": idfp,
        "idfn": idfn,
        "idp": idtp / num_hyp if num_hyp else float("nan"),
        "idr": idtp / num_gt if num_gt else float("nan"),
        "idf1": 2 * idtp / (num_gt + num_hyp) if num_gt + num_hyp else float("nan"),
        "num_gt_ids": int(len(gt_ids)),
        "num_hyp_ids": int(len(hyp_ids)),
    }


def _printed(values: np.ndarray) -> np.ndarray:
    """Values as the two-decimal integers a MOTChallenge file holds (x100)."""
    return np.array(
        [[round(float(f"{v:.2f}") * 100) for v in row] for row in values], dtype=np.int64
    )


def compare_to_reference(ours: np.ndarray, reference: np.ndarray) -> dict:
    """Parity of two MOTChallenge result files of one sequence, up to a relabelling of ids.

    Rows of a frame are paired by a minimum-cost assignment on the largest coordinate difference;
    the id pairs of all frames must form one bijection.

    Args:
        ours, reference: (N, >=6) rows ``frame, id, left, top, width, height``.

    Returns:
        dict with ``rows`` / ``reference_rows``, ``frames`` (frames with a row in either), lists
        ``frames_with_different_counts``, ``frames_with_different_coordinates``, ``id_conflicts``
        (id pairs that break the bijection), ``max_abs_deviation`` (largest coordinate difference of
        the paired rows as printed), ``differing_values`` and ``identical`` (all of it empty/zero).
    """
    ours_by, ref_by = _by_frame(ours), _by_frame(reference)
    frames = sorted(set(ours_by) | set(ref_by))
    empty = np.zeros((0, 6))
    count_frames, coord_frames = [], []
    forward: dict[int, int] = {}
    backward: dict[int, int] = {}
    conflicts: list[tuple[int, int, int]] = []
    max_dev = 0
    differing = 0
    for frame in frames:
        a = ours_by.get(frame, empty)
        b = ref_by.get(frame, empty)
        if len(a) != len(b):
            count_frames.append(frame)
        if not len(a) or not len(b):
            continue
        pa, pb = _printed(a[:, 2:6]), _printed(b[:, 2:6])
        distance = np.abs(pa[:, None, :] - pb[None, :, :]).max(axis=2)
        rows, cols = linear_sum_assignment(distance)
        frame_dev = int(distance[rows, cols].max())
        if frame_dev:
            coord_frames.append(frame)
            differing += int((pa[rows] != pb[cols]).sum())
        max_dev = max(max_dev, frame_dev)
        for r, c in zip(rows, cols, strict=True):
            mine, theirs = int(a[r, 1]), int(b[c, 1])
            if (
                forward.setdefault(mine, theirs) != theirs
                or backward.setdefault(theirs, mine) != mine
            ):
                conflicts.append((frame, mine, theirs))
    return {
        "rows": int(len(ours)),
        "reference_rows": int(len(reference)),
        "frames": len(frames),
        "frames_with_different_counts": count_frames,
        "frames_with_different_coordinates": coord_frames,
        "id_conflicts": conflicts,
        "ids": len(forward),
        "max_abs_deviation": max_dev / 100.0,
        "differing_values": differing,
        "identical": not (count_frames or coord_frames or conflicts)
        and len(ours) == len(reference),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="MOTA/IDF1/IDsw against a gt.txt, or parity with a reference."
    )
    target = parser.add_mutually_exclusive_group(required=True)
    target.add_argument(
        "--gt", help="MOTChallenge ground truth (frame,id,left,top,width,height,conf,...)"
    )
    target.add_argument(
        "--reference", help="reference tracker output to compare with, up to id relabelling"
    )
    parser.add_argument("results", nargs="+", help="tracker result files (MOTChallenge format)")
    parser.add_argument(
        "--iou", type=float, default=IOU_THRESHOLD, help="match IoU threshold (default 0.5)"
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args(argv)
    target_rows = read_mot_rows(args.gt or args.reference)
    report = {}
    for path in args.results:
        rows = read_mot_rows(path)
        if args.gt:
            report[path] = evaluate(target_rows, rows, args.iou)
        else:
            report[path] = compare_to_reference(rows, target_rows)
    if args.json:
        print(json.dumps(report, indent=2))
    elif args.gt:
        print(
            f"{'result':40s} {'MOTA':>7s} {'IDF1':>7s} {'IDsw':>5s} "
            f"{'FP':>6s} {'FN':>6s} {'MOTP':>6s}"
        )
        for path, m in report.items():
            print(
                f"{path[-40:]:40s} {100 * m['mota']:7.2f} {100 * m['idf1']:7.2f} {m['idsw']:5d} "
                f"{m['fp']:6d} {m['fn']:6d} {m['motp']:6.3f}"
            )
    else:
        for path, p in report.items():
            print(
                f"{path}: identical={p['identical']} rows {p['rows']}/{p['reference_rows']}, "
                f"count-differing frames {len(p['frames_with_different_counts'])}, "
                f"coordinate-differing frames {len(p['frames_with_different_coordinates'])}, "
                f"id conflicts {len(p['id_conflicts'])}, max deviation {p['max_abs_deviation']:.2f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
