"""A plain per-stream python/numpy SORT, written from docs/SORT_BEHAVIOUR.md for comparison.

This is the baseline of ``experiments/bench_tracking.py`` and an independent float64 cross-check of
the JAX tracker: one python object per stream, called once per frame, the tracks of a stream held in
numpy arrays with full 7x7 covariances (batched over the tracks of the stream), scipy's
``linear_sum_assignment`` for the optimal assignment. No JAX.

Run it on MOTChallenge files::

    python -m experiments.sort_numpy_loop ../shared/data/mot15/TUD-Campus/det.txt --out /tmp/np_out
"""

import argparse
import os
import sys
import time

import numpy as np
from scipy.optimize import linear_sum_assignment

# Constants of the constant-velocity model (docs/SORT_BEHAVIOUR.md, "State and filter").
_F = np.eye(7)
_F[0, 4] = _F[1, 5] = _F[2, 6] = 1.0
_H = np.eye(4, 7)
_R = np.diag([1.0, 1.0, 10.0, 10.0])
_Q = np.diag([1.0, 1.0, 1.0, 1.0, 0.01, 0.01, 0.0001])
_P0 = np.diag([10.0, 10.0, 10.0, 10.0, 1e4, 1e4, 1e4])


def _xyxy_to_z(boxes_xyxy: np.ndarray) -> np.ndarray:
    """(N, 4) x1 y1 x2 y2 -> (N, 4) u v s r."""
    width = boxes_xyxy[:, 2] - boxes_xyxy[:, 0]
    height = boxes_xyxy[:, 3] - boxes_xyxy[:, 1]
    return np.stack(
        [
            boxes_xyxy[:, 0] + width / 2.0,
            boxes_xyxy[:, 1] + height / 2.0,
            width * height,
            width / height,
        ],
        axis=1,
    )


def _x_to_xyxy(x: np.ndarray) -> np.ndarray:
    """(N, 7) states -> (N, 4) x1 y1 x2 y2."""
    width = np.sqrt(x[:, 2] * x[:, 3])
    height = x[:, 2] / width
    return np.stack(
        [
            x[:, 0] - width / 2.0,
            x[:, 1] - height / 2.0,
            x[:, 0] + width / 2.0,
            x[:, 1] + height / 2.0,
        ],
        axis=1,
    )


def _iou(dets_xyxy: np.ndarray, tracks_xyxy: np.ndarray) -> np.ndarray:
    """(N, 4), (M, 4) -> (N, M) intersection over union."""
    a = dets_xyxy[:, None, :]
    b = tracks_xyxy[None, :, :]
    inter_w = np.maximum(0.0, np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]))
    inter_h = np.maximum(0.0, np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]))
    inter = inter_w * inter_h
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return inter / (area_a + area_b - inter)


class NumpySort:
    """SORT for one stream. ``update`` is called once per frame with (N, 4) xyxy boxes."""

    def __init__(self, max_age: int = 1, min_hits: int = 3, iou_threshold: float = 0.3):
        self.max_age = max_age
        self.min_hits = min_hits
        self.iou_threshold = iou_threshold
        self.x = np.zeros((0, 7))
        self.P = np.zeros((0, 7, 7))
        self.age = np.zeros(0, dtype=np.int64)
        self.hits = np.zeros(0, dtype=np.int64)
        self.hit_streak = np.zeros(0, dtype=np.int64)
        self.time_since_update = np.zeros(0, dtype=np.int64)
        self.ids = np.zeros(0, dtype=np.int64)
        self.next_id = 1
        self.frame_count = 0
        self.hungarian_frames = 0  # frames where the threshold shortcut did not apply

    def _associate(self, dets_xyxy: np.ndarray, tracks_xyxy: np.ndarray) -> np.ndarray:
        """(K, 2) matched (detection, track) index pairs."""
        if len(tracks_xyxy) == 0 or len(dets_xyxy) == 0:
            return np.zeros((0, 2), dtype=np.int64)
        iou = _iou(dets_xyxy, tracks_xyxy)
        above = iou > self.iou_threshold
        if above.any() and above.sum(axis=1).max() <= 1 and above.sum(axis=0).max() <= 1:
            pairs = np.argwhere(above)
        else:
            self.hungarian_frames += 1
            rows, cols = linear_sum_assignment(-iou)
            pairs = np.stack([rows, cols], axis=1)
        keep = iou[pairs[:, 0], pairs[:, 1]] >= self.iou_threshold
        return pairs[keep]

    def update(self, dets_xyxy: np.ndarray) -> np.ndarray:
        """One frame. Returns (K, 5) rows ``x1, y1, x2, y2, id`` of the reported tracks."""
        self.frame_count += 1
        # Predict.
        grow = (self.x[:, 6] + self.x[:, 2]) <= 0
        self.x[grow, 6] = 0.0
        self.x = self.x @ _F.T
        self.P = _F @ self.P @ _F.T + _Q
        self.age += 1
        self.hit_streak[self.time_since_update > 0] = 0
        self.time_since_update += 1
        predicted = _x_to_xyxy(self.x)
        finite = ~np.isnan(predicted).any(axis=1)
        if not finite.all():
            self._keep(finite)
            predicted = predicted[finite]

        pairs = self._associate(dets_xyxy, predicted)
        if len(pairs):
            det_rows, track_rows = pairs[:, 0], pairs[:, 1]
            self.time_since_update[track_rows] = 0
            self.hits[track_rows] += 1
            self.hit_streak[track_rows] += 1
            x = self.x[track_rows]
            P = self.P[track_rows]
            z = _xyxy_to_z(dets_xyxy[det_rows])
            y = z - x[:, :4]
            S = P[:, :4, :4] + _R
            K = P[:, :, :4] @ np.linalg.inv(S)
            self.x[track_rows] = x + np.einsum("nij,nj->ni", K, y)
            I_KH = np.eye(7) - K @ _H
            self.P[track_rows] = I_KH @ P @ I_KH.transpose(0, 2, 1) + K @ _R @ K.transpose(0, 2, 1)

        unmatched = np.setdiff1d(np.arange(len(dets_xyxy)), pairs[:, 0] if len(pairs) else [])
        count = len(unmatched)
        if count:
            z = _xyxy_to_z(dets_xyxy[unmatched])
            self.x = np.concatenate([self.x, np.concatenate([z, np.zeros((count, 3))], axis=1)])
            self.P = np.concatenate([self.P, np.broadcast_to(_P0, (count, 7, 7))])
            zeros = np.zeros(count, dtype=np.int64)
            self.age = np.concatenate([self.age, zeros])
            self.hits = np.concatenate([self.hits, zeros])
            self.hit_streak = np.concatenate([self.hit_streak, zeros])
            self.time_since_update = np.concatenate([self.time_since_update, zeros])
            self.ids = np.concatenate([self.ids, self.next_id + np.arange(count)])
            self.next_id += count

        reported = (self.time_since_update < 1) & (
            (self.hit_streak >= self.min_hits) | (self.frame_count <= self.min_hits)
        )
        output = np.concatenate([_x_to_xyxy(self.x[reported]), self.ids[reported, None]], axis=1)
        self._keep(self.time_since_update <= self.max_age)
        return output

    def _keep(self, mask: np.ndarray) -> None:
        for name in ("x", "P", "age", "hits", "hit_streak", "time_since_update", "ids"):
            setattr(self, name, getattr(self, name)[mask])


def run_stream(frames_dets: list[np.ndarray], **params) -> list[np.ndarray]:
    """Run one stream: (N_f, 4) xyxy arrays, one per frame from frame 1 -> per-frame outputs."""
    tracker = NumpySort(**params)
    return [tracker.update(dets) for dets in frames_dets]


def split_frames(frames: np.ndarray, boxes_xyxy: np.ndarray, num_frames: int) -> list[np.ndarray]:
    """Group sorted rows by 1-based frame into (N_f, 4) arrays for frames 1..num_frames."""
    bounds = np.searchsorted(frames, np.arange(1, num_frames + 2))
    return [boxes_xyxy[bounds[i] : bounds[i + 1]] for i in range(num_frames)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("det_files", nargs="+", help="MOTChallenge det.txt files")
    parser.add_argument("--out", required=True, help="output folder (one <name>.txt per input)")
    args = parser.parse_args(argv)
    # Imported here so that the module stays importable without the tracking package on the path.
    from tracking.__main__ import output_names
    from tracking.motio import read_detections, write_tracks

    os.makedirs(args.out, exist_ok=True)
    for path, name in zip(args.det_files, output_names(args.det_files), strict=True):
        sequence = read_detections(path)
        start = time.perf_counter()
        outputs = run_stream(
            split_frames(sequence.frames, sequence.boxes_xyxy, sequence.num_frames)
        )
        elapsed = time.perf_counter() - start
        frames = np.concatenate([np.full(len(o), i + 1) for i, o in enumerate(outputs)])
        rows = np.concatenate(outputs)
        write_tracks(os.path.join(args.out, name), frames, rows[:, 4], rows[:, :4])
        print(f"{path}: {sequence.num_frames} frames in {elapsed:.3f} s -> {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
