"""The two modes of the experiment and the recall breakdown.

* **per frame, no tracking** (:func:`run_per_frame`): every step takes one frame of every camera as one batch,
  resized as the pipeline resizes (``cv2.INTER_AREA`` to ``round(h * scale), round(w * scale)``), letterboxed on the
  pipeline's canvas, detected with the same compiled RetinaFace and post-processing capacities, and every face is
  aligned, embedded (batched, padded to the pipeline's face-count buckets) and matched to the gallery on its own.
  No state crosses frames, so this is the evidence-free baseline; it is implemented from FaceDetector + Recognizer +
  Gallery rather than through the pipeline, because even ``recognize_every=1`` sums votes along a track. Detections
  down to ``STORE_MIN_SCORE`` are kept (embedded outside the timed part) so that the threshold and the detector score
  can be swept offline and the breakdown can tell "not detected" from "detected below min_face_score".
* **tracking** (:func:`run_tracking`): ``FacePipeline`` exactly as users run it (``jaxface.job.loop.run_job`` with a
  ``MemorySink``, which is what ``FacePipeline.process`` does, kept here to read the run report with its timings).

Both return predictions in the labels' pixels (native 320x240), one list per camera and frame.
"""

import time
from dataclasses import dataclass, replace

import numpy as np

from jaxface.detector import letterbox
from jaxface.job.config import EMBED_BUCKETS, PipelineConfig
from jaxface.pipeline import FacePipeline
from jaxface.recognizer import bucket_size

from .scoring import UNKNOWN, Prediction, centre_inside

STORE_MIN_SCORE = (
    0.1  # the per-frame mode keeps (and embeds) detections down to this score for the analysis
)


def resize_area(frame: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    import cv2

    if frame.shape[:2] == tuple(hw):
        return frame
    return cv2.resize(frame, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def scaled_hw(hw, scale: float) -> tuple[int, int]:
    """The pipeline's processing size for a frame of size ``hw`` at ``scale``."""
    return max(1, round(hw[0] * scale)), max(1, round(hw[1] * scale))


def canvas_for(proc_hw: list[tuple[int, int]]) -> tuple[int, int]:
    """The canvas the runner letterboxes a step's frames on (``jaxface.job.loop.run_job``: the exact largest
    processed size), mirrored so that both modes give the detector the same input."""
    return max(h for h, _ in proc_hw), max(w for _, w in proc_hw)


def downscale_cameras(
    cameras: list[np.ndarray], scale: float
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Cameras resized to ``scale`` (area interpolation) and the factor (4,) that maps their boxes back."""
    out, back = [], []
    for cam in cameras:
        h, w = cam.shape[1:3]
        hw = scaled_hw((h, w), scale)
        out.append(np.stack([resize_area(f, hw) for f in cam]))
        back.append(np.array([w / hw[1], h / hw[0], w / hw[1], h / hw[0]], np.float32))
    return out, back


def camera_input(
    cameras: list[np.ndarray],
    scale: float,
    upsample: float | None = None,
    interpolation: str = "area",
) -> tuple[list[np.ndarray], list[np.ndarray] | None, float]:
    """What the cameras deliver and what the pipeline is told, for one condition of the experiment.

    * ``upsample`` None: the native frames, and the pipeline's ``scale`` does the downscaling (the protocol);
    * ``interpolation="area"``: the frames arrive small (downscaled here, ``INTER_AREA``) and the pipeline enlarges
      them by ``upsample`` with its own ``scale`` option (which resizes with ``INTER_AREA`` in both directions);
    * ``interpolation="linear"``: the same small frames enlarged here with ``INTER_LINEAR`` and given to the
      pipeline at ``scale=1``: a prototype of a runner that picks ``INTER_LINEAR`` when enlarging.

    Returns (camera arrays, factors from their pixels to the label pixels or None, the pipeline's scale).
    """
    import cv2

    if upsample is None:
        return cameras, None, scale
    small, back = downscale_cameras(cameras, scale)
    if interpolation == "area":
        return small, back, upsample
    if interpolation != "linear":
        raise ValueError(f"interpolation must be 'area' or 'linear', got {interpolation!r}")
    big, back2 = [], []
    for cam, _b, native in zip(small, back, cameras):
        hw = scaled_hw(cam.shape[1:3], upsample)
        big.append(
            np.stack([cv2.resize(f, (hw[1], hw[0]), interpolation=cv2.INTER_LINEAR) for f in cam])
        )
        back2.append(np.array([native.shape[2] / hw[1], native.shape[1] / hw[0]] * 2, np.float32))
    return big, back2, 1.0


def backfill(
    rows: list[list], lengths: list[int], back: list[np.ndarray] | None = None
) -> list[list[list[Prediction]]]:
    """Prototype of an offline option: every row of a track gets the track's final identity (its last row's: the
    evidence only grows, so that is the name all of the track's recognitions vote for), instead of the identity
    known at the time of each frame. Returns predictions like :func:`run_tracking`'s."""
    back = back or [np.ones(4, np.float32)] * len(rows)
    out = []
    for c, cam_rows in enumerate(rows):
        final = {}
        for r in cam_rows:  # rows come in frame order
            final[r.track_id] = r.identity
        frames: list[list[Prediction]] = [[] for _ in range(lengths[c])]
        for r in cam_rows:
            box = tuple(float(v) for v in np.asarray(r.box_xyxy, np.float32) * back[c])
            frames[r.frame - 1].append(Prediction(box, final[r.track_id]))
        out.append(frames)
    return out


class Models:
    """The detector and recogniser, loaded once and shared by every run (so each shape compiles once)."""

    def __init__(self, weights=None, recognizer: str = "mobilefacenet"):
        from jaxface.detector import FaceDetector
        from jaxface.recognizer import Recognizer

        self.weights = weights
        self.recognizer_name = recognizer
        self.recognizer = Recognizer(weights, recognizer)
        self.detector = FaceDetector(weights, config=PipelineConfig().detector_config())
        self._warm: set = set()

    def pipeline(self, gallery, config: PipelineConfig) -> FacePipeline:
        pipe = FacePipeline(
            gallery=gallery, weights=self.weights, recognizer=self.recognizer_name, config=config
        )
        pipe.recognizer = self.recognizer  # share the compiled alignment + embedding across runs
        return pipe

    def warm_up(self, canvas_shape: tuple[int, int, int]) -> float:
        """Compile the embedding for the face-count buckets these clips use (1..8) on this canvas; seconds taken."""
        t0 = time.perf_counter()
        if tuple(canvas_shape) in self._warm:
            return 0.0
        self._warm.add(tuple(canvas_shape))
        c, h, w = canvas_shape
        frames = np.zeros((c, h, w, 3), np.uint8)
        for k in (1, 2, 4, 8):
            lmk = np.tile(
                np.array([[30, 40], [60, 40], [45, 55], [33, 70], [57, 70]], np.float32),
                (c, k, 1, 1),
            )
            self.recognizer.embed(frames, lmk, np.ones((c, k), bool))
        return time.perf_counter() - t0


# ---- per frame, no tracking ------------------------------------------------------------------------------------
@dataclass
class FrameRecords:
    """Every detection of one camera frame (score > STORE_MIN_SCORE): boxes in label pixels, scores, and the best
    cosine similarity to each gallery person (P columns, in ``people`` order)."""

    boxes: np.ndarray  # (N, 4)
    scores: np.ndarray  # (N,)
    person_sims: np.ndarray  # (N, P)


def _embed_selected(recognizer, canvas, landmarks, select) -> dict:
    """Embeddings of the selected (camera, slot) faces, packed into the pipeline's bucket widths."""
    num = select.shape[0]
    items = [list(np.nonzero(select[c])[0]) for c in range(num)]
    most = max((len(i) for i in items), default=0)
    if most == 0:
        return {}
    width = bucket_size(most, EMBED_BUCKETS)
    lmk = np.zeros((num, width, 5, 2), np.float32)
    valid = np.zeros((num, width), bool)
    for c, slots in enumerate(items):
        for j, s in enumerate(slots):
            lmk[c, j] = landmarks[c, s]
            valid[c, j] = True
    emb = recognizer.embed(canvas, lmk, valid)
    return {(c, s): emb[c, j] for c, slots in enumerate(items) for j, s in enumerate(slots)}


def person_similarities(gallery, embeddings: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """(M, P) best cosine of each embedding to each person's photos, and the P names (gallery order)."""
    emb, owners, names = gallery.embeddings()
    q = embeddings / np.maximum(np.linalg.norm(embeddings, axis=1, keepdims=True), 1e-12)
    sims = q @ emb.T
    out = np.full((q.shape[0], len(names)), -1.0, np.float32)
    for p in range(len(names)):
        cols = owners == p
        if cols.any():
            out[:, p] = sims[:, cols].max(axis=1)
    return out, names


def run_per_frame(
    models: Models,
    gallery,
    cameras: list[np.ndarray],
    scale: float = 1.0,
    back: list[np.ndarray] | None = None,
    min_face_score: float = 0.5,
) -> dict:
    """The no-tracking mode. ``cameras``: (F, H, W, 3) uint8 BGR arrays; ``back``: per camera the factor (4,) from
    the cameras' pixels to the label pixels (default 1). Returns ``records`` (per camera, per frame
    :class:`FrameRecords`), ``people`` and the timing of the real mode (detect + embed + match of the faces above
    ``min_face_score``, resize included; steady state after the first step)."""
    num = len(cameras)
    back = back or [np.ones(4, np.float32)] * num
    det = models.detector
    rec = models.recognizer
    in_hw = [c.shape[1:3] for c in cameras]
    proc_hw = [scaled_hw(hw, scale) for hw in in_hw]
    canvas_hw = canvas_for(proc_hw)
    to_input = [
        np.array([w / p[1], h / p[0], w / p[1], h / p[0]], np.float32) * b
        for (h, w), p, b in zip(in_hw, proc_hw, back)
    ]
    steps = max(len(c) for c in cameras)
    models.warm_up((num, *canvas_hw))  # embedding buckets compiled before the clock starts
    records: list[list[FrameRecords]] = [[] for _ in range(num)]
    people = None
    step_times, camera_frames, truncated = [], [], 0
    for t in range(steps):
        t0 = time.perf_counter()
        alive = np.array([t < len(c) for c in cameras])
        frames = [
            resize_area(cameras[c][t], proc_hw[c]) if alive[c] else np.zeros((1, 1, 3), np.uint8)
            for c in range(num)
        ]
        canvas, sizes = letterbox(frames, canvas_hw, det.model_config.mean_bgr)
        import jax

        out = jax.device_get(det.detect_arrays(canvas, sizes, min_score=STORE_MIN_SCORE))
        valid = out.valid & alive[:, None]
        strong = valid & (out.scores > min_face_score)
        emb = _embed_selected(rec, canvas, out.landmarks, strong)
        if emb:
            gallery.match(
                np.stack(list(emb.values()))
            )  # the real mode's matching cost (names derived below)
        step_times.append(time.perf_counter() - t0)
        camera_frames.append(int(alive.sum()))
        emb.update(
            _embed_selected(rec, canvas, out.landmarks, valid & ~strong)
        )  # analysis only, untimed
        truncated += int((out.num_candidates > det.config.pre_nms_topk).sum())
        for c in range(num):
            if not alive[c]:
                continue
            slots = [s for s in np.nonzero(valid[c])[0]]
            if slots:
                sims, people = person_similarities(gallery, np.stack([emb[(c, s)] for s in slots]))
            else:
                sims = np.zeros((0, len(gallery.embeddings()[2])), np.float32)
            records[c].append(
                FrameRecords(
                    out.boxes[c, slots].reshape(-1, 4) * to_input[c],
                    out.scores[c, slots].reshape(-1),
                    sims,
                )
            )
    people = people or gallery.embeddings()[2]
    steady = sum(step_times[1:])
    frames_steady = sum(camera_frames[1:])
    return {
        "records": records,
        "people": people,
        "first_step_s": step_times[0],
        "camera_frames": sum(camera_frames),
        "steady_s": steady,
        "camera_frames_per_s": frames_steady / steady if steady > 0 else None,
        "truncated_frames": truncated,
    }


def per_frame_predictions(
    records: list[list[FrameRecords]],
    people: list[str],
    threshold: float,
    min_face_score: float = 0.5,
) -> list[list[list[Prediction]]]:
    """The no-tracking predictions at a threshold and detector score: best person by best cosine, 'unknown' below
    ``threshold`` (as ``Gallery.match``)."""
    out = []
    for cam in records:
        frames = []
        for r in cam:
            preds = []
            for box, score, sims in zip(r.boxes, r.scores, r.person_sims):
                if score <= min_face_score:
                    continue
                p = int(np.argmax(sims))
                preds.append(
                    Prediction(
                        tuple(float(v) for v in box), people[p] if sims[p] >= threshold else UNKNOWN
                    )
                )
            frames.append(preds)
        out.append(frames)
    return out


# ---- tracking -----------------------------------------------------------------------------------------------
def run_tracking(
    models: Models,
    gallery,
    cameras: list[np.ndarray],
    config: PipelineConfig,
    back: list[np.ndarray] | None = None,
    sort_min_hits: int | None = None,
) -> dict:
    """The pipeline on the cameras (one batch of all cameras per step). Returns ``predictions`` (label pixels),
    ``rows`` (the pipeline's TrackRows) and the run ``report`` (timings).

    ``sort_min_hits`` overrides the tracker's min_hits after the pipeline is built: a prototype for ``min_hits=0``
    (report a track from its birth frame), which ``tracking.SortConfig`` accepts but ``PipelineConfig`` refuses."""
    from jaxface.job.loop import run_job
    from jaxface.job.sinks import MemorySink

    num = len(cameras)
    back = back or [np.ones(4, np.float32)] * num
    pipe = models.pipeline(gallery, config)
    if sort_min_hits is not None:
        pipe.sort_config = replace(pipe.sort_config, min_hits=sort_min_hits)
    proc = [scaled_hw(c.shape[1:3], config.scale) for c in cameras]
    models.warm_up((num, *canvas_for(proc)))
    sink = MemorySink()
    report = run_job(
        pipe, cameras, sink, names=[f"camera{i}" for i in range(num)], fps=25.0, progress=False
    )
    if report.get("status") != "complete":
        raise RuntimeError(f"pipeline run failed: {report} {sink.errors}")
    predictions, centres = [], []
    for c, cam in enumerate(cameras):
        frames: list[list[Prediction]] = [[] for _ in range(len(cam))]
        lmk: list[list] = [[] for _ in range(len(cam))]
        for r in sink.rows[c]:
            box = tuple(float(v) for v in np.asarray(r.box_xyxy, np.float32) * back[c])
            frames[r.frame - 1].append(Prediction(box, r.identity))
            if r.landmarks is not None:
                lmk[r.frame - 1].append(
                    tuple(np.asarray(r.landmarks, np.float32).mean(axis=0) * back[c][:2])
                )
        predictions.append(frames)
        centres.append(lmk)
    return {
        "predictions": predictions,
        "landmark_centres": centres,
        "rows": sink.rows,
        "report": report,
        "threshold": pipe.threshold,
        "back": back,
        "lengths": [len(c) for c in cameras],
    }


# ---- where the recall goes -------------------------------------------------------------------------------------
BREAKDOWN = (
    ("tp", "correct (TP)"),
    ("wrong", "wrong name (FP)"),
    (
        "not_detected",
        f"FN: no detection at all (score > {STORE_MIN_SCORE:.1f}): too small / not found",
    ),
    ("low_score", "FN: detected only below min_face_score"),
    ("no_track", "FN: detected, but no reported track (min_hits / broken streak)"),
    ("box_off", "FN: reported, but the track's (Kalman) box centre falls outside the labelled box"),
    ("unknown_recognisable", "FN: track unknown, though this frame alone matches the right person"),
    (
        "unknown_weak",
        "FN: track unknown, evidence too weak (this frame below threshold or another name)",
    ),
)


def breakdown(
    outcomes: list[list[str]],
    records: list[list[FrameRecords]],
    labels: list[np.ndarray],
    persons: list[str],
    people: list[str],
    threshold: float,
    min_face_score: float,
    landmark_centres: list[list[list]] | None = None,
) -> dict:
    """Classify every labelled face of a tracking run by what happened to it, using the per-frame records of the
    same scale (the same detector on the same frames) for what the frame alone would give. ``landmark_centres``
    (per camera and frame, the mean of the five landmarks of each reported row, label pixels) tells a face whose
    detection was tracked and reported, but with a box whose centre left the labelled box (``box_off``)."""
    cats = {k: 0 for k, _ in BREAKDOWN}
    per_clip = []
    true_sims = []  # the per-frame similarity to the right person of each detected labelled face
    for c, (outs, recs, boxes, person) in enumerate(zip(outcomes, records, labels, persons)):
        clip = {k: 0 for k, _ in BREAKDOWN}
        p_true = people.index(person)
        clip_seen: list = []
        for outcome, r, box in zip(outs, recs, boxes):
            inside = [i for i, b in enumerate(r.boxes) if centre_inside(b, box)]
            strong = [i for i in inside if r.scores[i] > min_face_score]
            if strong:
                lc = (box[:2] + box[2:]) / 2
                i = min(
                    strong,
                    key=lambda j: float(np.linalg.norm((r.boxes[j, :2] + r.boxes[j, 2:]) / 2 - lc)),
                )
                sims = r.person_sims[i]
                true_sims.append(float(sims[p_true]))
                frame_ok = bool(sims[p_true] >= threshold and int(np.argmax(sims)) == p_true)
            if outcome in ("tp", "wrong"):
                key = outcome
            elif outcome == "missed":
                key = "not_detected" if not inside else ("low_score" if not strong else "no_track")
                if key == "no_track" and landmark_centres is not None:
                    f = len(clip_seen)
                    if any(
                        box[0] <= x <= box[2] and box[1] <= y <= box[3]
                        for x, y in landmark_centres[c][f]
                    ):
                        key = "box_off"
            else:
                key = "unknown_recognisable" if (strong and frame_ok) else "unknown_weak"
            clip[key] += 1
            cats[key] += 1
            clip_seen.append(key)
        per_clip.append(clip)
    return {
        "total": cats,
        "clips": per_clip,
        "true_person_similarity": true_sims,
        "labels": dict(BREAKDOWN),
    }


def with_overrides(config: PipelineConfig, **kw) -> PipelineConfig:
    return replace(config, **kw)
