"""Pose from the trained 17-point PFLD against pose from RetinaFace's five points: is it worth running in the job?

One command, four parts (docs/pose.md has the results and the decision):

1. **Conversion check** (no golden fixture exists for ``pfld17_w050_trained_abyssss52.pth.tar``): RetinaFace's faces
   (score > 0.8) on the photos of ../shared/data/photos, every 10th frame of the 4 YouTube Faces clips and of the
   hamilton clip; PFLD17 on their boxes. Its eye centres (WFLW 96/97), nose tip (54) and mouth corners (76/82)
   against RetinaFace's five points: normalised mean error (mean distance / RetinaFace's inter-ocular distance),
   per point and overall; the share of the 17 points inside the face box (and inside the 1.1 x crop); the left/right
   order (left eye and left mouth corner on the image's left of their partners, along RetinaFace's eye axis).
2. **Separation of frontal and profile faces** on the identity evaluation's footage (the job's own recognitions,
   native scale): the labelled person's faces of the 4 clips (YouTube Faces frames of people facing the camera
   most of the time) against the faces of the unlabelled helmeted player of Aaron_Guiel/5, in profile in every frame
   (docs/identity_eval.md: the face the foamliu model names Obama). Per pose source: the ROC AUC of its frontal score,
   median |yaw| of each set.
3. **Final names** of the batch pass on the same footage (native and 1/3), the identity evaluation's gallery, P/R/F
   as ``experiments/eval_grouping.py --names`` counts them, with quality weights from: none (the default, unweighted
   vote), the store's quality (detection score x size x five-point frontalness, what ``weighted=True`` uses), and
   detection score x size x the Gaussian frontal score (:func:`jaxface.pose.pose_quality`) of pose from the five
   points and of pose from PFLD17 (run at the processed size on the faces the job embedded).
4. **Cost per face**: PFLD17 (jitted, batched crops of the faces of one frame, C=1) and the solvePnP calls, medians
   of repeats, compile time apart, side by side with the five-point pose.

    python experiments/eval_pose.py [--weights DIR] [--work DIR] [--quick] [--out experiments/results/eval_pose.json]

``--work DIR`` keeps the gallery and the job's runs (a later call with the same DIR reuses them); ``--quick`` runs
parts 1 and 4 on fewer faces and part 3 at native scale only; ``--parts check,cost,names`` picks parts. Without ``--weights`` the checkpoints of
../shared/weights are converted into the work folder.
"""

import argparse
import json
import os
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxface._shared import shared_path  # noqa: E402

FIVE = ("left eye", "right eye", "nose tip", "left mouth", "right mouth")
MIN_SCORE = 0.8


def load(path):
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"{path}: unreadable image")
    return image


def video_frames(path, every: int):
    import cv2

    cap = cv2.VideoCapture(str(path))
    out, i = [], 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        if i % every == 0:
            out.append(frame)
        i += 1
    cap.release()
    return out


def check_images(quick: bool):
    """(source, BGR image) pairs of part 1."""
    from experiments.identity_eval.data import load_clips, read_frame

    every = 40 if quick else 10
    items = []
    photos = shared_path("data", "photos")
    for p in sorted(photos.iterdir()):
        if p.is_file() and p.suffix.lower() in (".jpg", ".jpeg", ".png"):
            items.append((f"photos/{p.name}", load(p)))
    for clip in load_clips():
        for i in range(0, len(clip.frames), every):
            items.append((f"youtube_faces/{clip.name}/{i}", read_frame(clip.frames[i])))
    hamilton = shared_path("data", "videos", "fr_short_hamilton_clip.mp4")
    for i, frame in enumerate(video_frames(hamilton, every)):
        items.append((f"hamilton/{i * every}", frame))
    return items


def faces_and_landmarks(weights, items):
    """Per detected face: source, RetinaFace box/score/5 points and PFLD17's 17 points (frame pixels)."""
    from jaxface.detector import FaceDetector
    from jaxface.landmarks import LandmarkDetector

    det = FaceDetector(weights)
    lmk = LandmarkDetector(weights, "pfld17")
    out = []
    for source, image in items:
        d = det.detect([image])[0]
        keep = d.scores > MIN_SCORE
        if not keep.any():
            continue
        res = lmk.detect_image(image, d.boxes[keep])
        for b, s, l5, l17 in zip(d.boxes[keep], d.scores[keep], d.landmarks[keep], res.landmarks98):
            out.append({"source": source, "box": b, "score": float(s), "lm5": l5, "lm17": l17})
    return out


def conversion_check(faces) -> dict:
    from jaxface.landmarks import FIVE_FROM_17, crop_boxes
    from jaxface.pose import pose_from_5, pose_from_17
    from jaxface.quality import frontalness

    lm5 = np.stack([f["lm5"] for f in faces]).astype(np.float64)
    lm17 = np.stack([f["lm17"] for f in faces]).astype(np.float64)
    boxes = np.stack([f["box"] for f in faces]).astype(np.float64)
    ours5 = lm17[:, list(FIVE_FROM_17)]
    iod = np.linalg.norm(lm5[:, 1] - lm5[:, 0], axis=-1)
    err = np.linalg.norm(ours5 - lm5, axis=-1) / iod[:, None]  # (N, 5)
    inside = (
        (lm17[..., 0] >= boxes[:, None, 0])
        & (lm17[..., 0] <= boxes[:, None, 2])
        & (lm17[..., 1] >= boxes[:, None, 1])
        & (lm17[..., 1] <= boxes[:, None, 3])
    )
    crops = np.asarray(crop_boxes(boxes.astype(np.float32)), np.float64)
    in_crop = (
        (lm17[..., 0] >= crops[:, None, 0])
        & (lm17[..., 0] <= crops[:, None, 0] + crops[:, None, 2])
        & (lm17[..., 1] >= crops[:, None, 1])
        & (lm17[..., 1] <= crops[:, None, 1] + crops[:, None, 2])
    )
    axis = (lm5[:, 1] - lm5[:, 0]) / iod[:, None]
    eyes_ordered = np.sum((ours5[:, 1] - ours5[:, 0]) * axis, -1) > 0
    mouth_ordered = np.sum((ours5[:, 4] - ours5[:, 3]) * axis, -1) > 0
    p5, p17 = pose_from_5(lm5), pose_from_17(lm17)
    ok = np.all(np.isfinite(p5), -1) & np.all(np.isfinite(p17), -1)
    groups = {}
    for f, e in zip(faces, err.mean(1)):
        groups.setdefault(f["source"].split("/")[0], []).append(float(e))
    return {
        "faces": len(faces),
        "min_detection_score": MIN_SCORE,
        "nme_mean": round(float(err.mean()), 4),
        "nme_median_per_face": round(float(np.median(err.mean(1))), 4),
        "nme_per_point": {n: round(float(v), 4) for n, v in zip(FIVE, err.mean(0))},
        "nme_by_source": {k: round(float(np.mean(v)), 4) for k, v in groups.items()},
        "faces_by_source": {k: len(v) for k, v in groups.items()},
        "faces_with_nme_over_0.25": int((err.mean(1) > 0.25).sum()),
        # profiles make RetinaFace's own points unreliable: the faces its five points call near-frontal
        "nme_mean_near_frontal (five-point frontalness >= 0.5)": round(
            float(err[frontalness(lm5) >= 0.5].mean()), 4
        ),
        "near_frontal_faces": int((frontalness(lm5) >= 0.5).sum()),
        "points_inside_box": round(float(inside.mean()), 4),
        "points_inside_box_except_chin_and_brows": round(
            float(inside[:, 4:13].mean() * 9 / 12 + inside[:, 14:].mean() * 3 / 12), 4
        ),
        "points_inside_crop": round(float(in_crop.mean()), 4),
        "left_right_eyes_in_order": round(float(eyes_ordered.mean()), 4),
        "left_right_mouth_in_order": round(float(mouth_ordered.mean()), 4),
        "pose_agreement": {
            "faces": int(ok.sum()),
            "yaw_correlation": round(float(np.corrcoef(p5[ok, 1], p17[ok, 1])[0, 1]), 3),
            "pitch_correlation": round(float(np.corrcoef(p5[ok, 0], p17[ok, 0])[0, 1]), 3),
            "roll_correlation": round(float(np.corrcoef(p5[ok, 2], p17[ok, 2])[0, 1]), 3),
            "median_abs_yaw_difference_deg": round(
                float(np.median(np.abs(p5[ok, 1] - p17[ok, 1]))), 2
            ),
        },
    }


# ---- parts 2 and 3: the identity evaluation's footage through the job -----------------------------------------
def job_runs(weights, work: Path, scales):
    """The job (online names, track store) on the evaluated part of the 4 clips at each scale; reused from
    ``work``."""
    from experiments.eval_grouping import names_cameras, names_gallery
    from experiments.identity_eval.data import load_clips
    from jaxface.gallery import Gallery
    from jaxface.job.config import PipelineConfig
    from jaxface.job.sinks import DirectorySink
    from jaxface.pipeline import FacePipeline
    from jaxface.run import run_with_store

    clips = load_clips()
    cam_root = work / "cams"
    if not cam_root.is_dir():
        tmp = work / "cams.partial"
        tmp.mkdir(parents=True, exist_ok=True)
        names_cameras(tmp, clips)
        tmp.rename(cam_root)
    cams = []
    for clip in clips:
        folder = cam_root / f"{clip.person}_eval"
        cams.append(
            (folder, clip.person, [clip.boxes[i] for i in range(clip.eval_start, len(clip.frames))])
        )
    t0 = time.perf_counter()
    if (work / "gallery.db").is_file():
        gallery = Gallery.open(work / "gallery.db")
    else:
        gallery = names_gallery(work / "gallery.db.partial", clips, weights)
        gallery.close()
        os.replace(work / "gallery.db.partial", work / "gallery.db")
        gallery = Gallery.open(work / "gallery.db")
    gallery_s = time.perf_counter() - t0
    runs = {}
    for scale in scales:
        run_dir = work / f"run_{scale:.3f}"
        if not (run_dir / "report.json").is_file():
            pipe = FacePipeline(gallery, weights, config=PipelineConfig(scale=scale))
            sink = DirectorySink(run_dir, checkpoint_every=100)
            t1 = time.perf_counter()
            report = run_with_store(
                pipe, [str(c[0]) for c in cams], sink, online=True, progress=False
            )
            report["wall_s"] = time.perf_counter() - t1
            (run_dir / "report.json").write_text(json.dumps(report, default=str))
        runs[scale] = run_dir
    return cams, gallery, runs, gallery_s


def recognitions(run_dir: Path):
    """Every stored recognition in the evidence's order (camera, track id, step) with its detection and camera."""
    db = sqlite3.connect(run_dir / "tracks.db")
    cams = {
        r[0]: {"path": r[1], "scale": (r[2], r[3])}
        for r in db.execute("SELECT camera, path, scale_x, scale_y FROM cameras")
    }
    rows = []
    for cam, tid, _step, frame, det, x1, y1, x2, y2, face_px, blob in db.execute(
        "SELECT camera, track_id, step, frame, det_score, x1, y1, x2, y2, face_px, landmarks "
        "FROM recognitions ORDER BY camera, track_id, step"
    ):
        rows.append(
            {
                "camera": cam,
                "track": int(tid),
                "frame": int(frame),
                "det_score": float(det),
                "box": np.array([x1, y1, x2, y2], np.float64),
                "face_px": float(face_px),
                "lm5": np.frombuffer(blob, "<f4").reshape(5, 2).astype(np.float64),
            }
        )
    db.close()
    return cams, rows


def pfld17_on_recognitions(weights, cams, rows):
    """PFLD17 on every recognised face, on the frame as the job processed it (downscaled with INTER_AREA at
    scale < 1), landmarks mapped back to input pixels; one batched call per frame."""
    import cv2

    from jaxface.job.cameras import processed_hw
    from jaxface.landmarks import LandmarkDetector

    lmk = LandmarkDetector(weights, "pfld17")
    by_frame = {}
    for i, r in enumerate(rows):
        by_frame.setdefault((r["camera"], r["frame"]), []).append(i)
    files = {c: sorted(p for p in Path(info["path"]).iterdir()) for c, info in cams.items()}
    out = [None] * len(rows)
    for (cam, frame), idx in by_frame.items():
        image = load(files[cam][frame - 1])
        sx, sy = cams[cam]["scale"]
        if abs(sx - 1) > 1e-9 or abs(sy - 1) > 1e-9:
            h, w = image.shape[:2]
            ph, pw = processed_hw(h, w, 1 / sx)
            image = cv2.resize(image, (pw, ph), interpolation=cv2.INTER_AREA)
        boxes = np.stack([rows[i]["box"] / np.array([sx, sy, sx, sy]) for i in idx])
        res = lmk.detect_image(image, boxes)
        for j, i in enumerate(idx):
            out[i] = res.landmarks98[j].astype(np.float64) * np.array([sx, sy])
    return np.stack(out)


def auc(pos, neg) -> float:
    """P(score of a random positive > that of a random negative), ties half."""
    pos, neg = np.asarray(pos, np.float64), np.asarray(neg, np.float64)
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    gt = (pos[:, None] > neg[None, :]).mean()
    eq = (pos[:, None] == neg[None, :]).mean()
    return float(gt + 0.5 * eq)


def labelled(rows, cams_by_path, run_cams):
    """Per recognition: 'person' (box centre inside the labelled box of its frame), 'player' (Aaron_Guiel/5's
    unlabelled profile player: any other face of that clip) or 'other'."""
    out = []
    for r in rows:
        person, boxes = cams_by_path[run_cams[r["camera"]]["path"]]
        b = boxes[r["frame"] - 1]
        cx, cy = (r["box"][0] + r["box"][2]) / 2, (r["box"][1] + r["box"][3]) / 2
        if b[0] <= cx <= b[2] and b[1] <= cy <= b[3]:
            out.append("person")
        elif person == "Aaron_Guiel":
            out.append("player")
        else:
            out.append("other")
    return out


def pose_sources(rows, lm17):
    """name -> (frontal score per recognition in [0, 1], angles or None)."""
    from jaxface.pose import pose_from_5, pose_from_17, pose_quality
    from jaxface.quality import frontalness

    lm5 = np.stack([r["lm5"] for r in rows])
    a5, a17 = pose_from_5(lm5), pose_from_17(lm17)
    return {
        "five_point_frontalness": (frontalness(lm5), None),
        "five_point_pnp": (pose_quality(a5), a5),
        "pfld17_pnp": (pose_quality(a17), a17),
    }


def separation(rows, labels, sources) -> dict:
    lab = np.array(labels)
    out = {"faces": {k: int((lab == k).sum()) for k in ("person", "player", "other")}}
    for name, (score, angles) in sources.items():
        entry = {
            "auc_person_vs_player": round(auc(score[lab == "person"], score[lab == "player"]), 4)
        }
        entry["median_score_person"] = round(float(np.median(score[lab == "person"])), 3)
        entry["median_score_player"] = round(float(np.median(score[lab == "player"])), 3)
        if angles is not None:
            yaw = np.abs(angles[:, 1])
            entry["median_abs_yaw_person"] = round(float(np.nanmedian(yaw[lab == "person"])), 1)
            entry["median_abs_yaw_player"] = round(float(np.nanmedian(yaw[lab == "player"])), 1)
            entry["auc_abs_yaw_player_vs_person"] = round(
                auc(
                    np.nan_to_num(yaw[lab == "player"], nan=90.0),
                    np.nan_to_num(yaw[lab == "person"], nan=90.0),
                ),
                4,
            )
        out[name] = entry
    return out


YAW_GATES = (30.0, 45.0, 60.0)
FRONTALNESS_GATES = (0.3, 0.5, 0.7)


def names_with_quality(run_dir, cams, gallery, rows, sources, thresholds) -> dict:
    """Final names (batch.decide) with every recognition's vote weighted by each quality variant, and with the
    votes of faces that a pose source calls non-frontal left out (a track left with no vote is unknown): weighting
    alone cannot change a track whose every vote names one person."""
    import dataclasses

    from experiments.eval_grouping import score_names
    from jaxface import batch
    from jaxface.gallery import Gallery
    from jaxface.quality import size_term
    from jaxface.trackstore import open_store

    db = open_store(run_dir)
    # the quality as this measurement was made (nose-offset frontalness); experiments/eval_face_quality.py compares
    # it with the pose-based one that is now the default
    evidence = batch.load_evidence(db, frontalness="offset")
    db.close()
    summary = json.loads((run_dir / "summary.json").read_text())
    csv_tracks = batch.read_csv_tracks(run_dir, summary["cameras"])
    order = list(summary["cameras"])
    gallery_names = {n for n, _ in gallery.people()}
    keys = [(r["camera"], r["track"]) for r in rows]
    spans, at = {}, 0
    for k in sorted(evidence):  # rows are in the same (camera, track, step) order as the evidence
        n = len(evidence[k].quality)
        assert keys[at : at + n] == [k] * n, "store order changed"
        spans[k] = (at, at + n)
        at += n
    assert at == len(rows)

    def with_quality(q):
        return {
            k: dataclasses.replace(ev, quality=[float(v) for v in q[slice(*spans[k])]])
            for k, ev in evidence.items()
        }

    def gated(keep):
        out = {}
        for k, ev in evidence.items():
            idx = [i for i in range(*spans[k]) if keep[i]]
            if idx:
                lo = spans[k][0]
                out[k] = dataclasses.replace(
                    ev,
                    steps=[ev.steps[i - lo] for i in idx],
                    frames=[ev.frames[i - lo] for i in idx],
                    quality=[ev.quality[i - lo] for i in idx],
                    embeddings=[ev.embeddings[i - lo] for i in idx],
                )
        return out

    base = np.array([r["det_score"] for r in rows]) * size_term([r["face_px"] for r in rows])
    variants = {"unweighted (default)": (evidence, False)}
    variants["weighted: store quality (det x size x frontalness)"] = (evidence, True)
    for name in ("five_point_pnp", "pfld17_pnp"):
        variants[f"weighted: det x size x {name}"] = (with_quality(base * sources[name][0]), True)
    variants["weighted: pfld17_pnp alone"] = (with_quality(sources["pfld17_pnp"][0]), True)
    for g in FRONTALNESS_GATES:
        keep = sources["five_point_frontalness"][0] >= g
        variants[f"gate: five_point_frontalness >= {g}"] = (gated(keep), False)
    for name in ("five_point_pnp", "pfld17_pnp"):
        yaw = np.abs(sources[name][1][:, 1])
        for g in YAW_GATES:
            variants[f"gate: {name} |yaw| <= {g:g}"] = (
                gated(np.nan_to_num(yaw, nan=90.0) <= g),
                False,
            )
    out = {}
    for t in thresholds:
        per = {}
        for vname, (ev, weighted) in variants.items():
            g = Gallery.open(gallery.path)
            # the gates are applied above, explicitly: none in decide (its default gates at |yaw| > 45)
            d = batch.decide(ev, csv_tracks, g, t, float(t), order, weighted=weighted, max_yaw=None)
            g.close()
            r = score_names(run_dir, cams, {k: v.identity for k, v in d.items()}, gallery_names)
            r.pop("per_clip")
            r["votes_kept"] = sum(len(e.quality) for e in ev.values())
            per[vname] = r
        out[str(t)] = per
    return out


# ---- part 4: cost per face -------------------------------------------------------------------------------------
def cost(weights, repeats: int) -> dict:
    import jax

    from jaxface.landmarks import LandmarkDetector
    from jaxface.pose import MODEL17_MM, pose_from_5, pose_from_5_batch, pose_from_17, project
    from jaxface.quality import frontalness

    lmk = LandmarkDetector(weights, "pfld17")
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (1, 360, 640, 3), dtype=np.uint8)
    out = {"backend": jax.default_backend(), "repeats": repeats, "per_batch": []}
    for k in (8, 32):
        boxes = np.zeros((1, k, 4), np.float32)
        boxes[0, :, :2] = rng.uniform(0, 500, (k, 2))
        boxes[0, :, 2:] = boxes[0, :, :2] + rng.uniform(40, 120, (k, 1))
        valid = np.ones((1, k), bool)
        t0 = time.perf_counter()
        lmk.detect(frame, boxes, valid)
        first = time.perf_counter() - t0
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            lmk.detect(frame, boxes, valid)
            times.append(time.perf_counter() - t0)
        med = statistics.median(times)
        out["per_batch"].append(
            {
                "faces": k,
                "first_call_s (compile)": round(first, 3),
                "median_ms": round(med * 1e3, 3),
                "ms_per_face": round(med * 1e3 / k, 3),
            }
        )
    # 256 synthetic faces: the 3-D model at random poses, 1.5 px of noise
    lm17 = np.stack(
        [
            project(MODEL17_MM, rng.uniform(-40, 40, 3), 3000.0, 600.0, (320, 180))
            for _ in range(256)
        ]
    )
    lm17 = lm17 + rng.normal(0, 1.5, lm17.shape)
    lm5 = lm17[:, [15, 16, 14, 10, 11]]
    for name, fn, arg in (
        ("pose_from_17 (solvePnP)", pose_from_17, lm17),
        ("pose_from_5 (solvePnP)", pose_from_5, lm5),
        ("pose_from_5_batch (NumPy, 256 faces at once)", pose_from_5_batch, lm5),
        ("five-point frontalness", frontalness, lm5),
    ):
        times = []
        for _ in range(max(3, repeats // 4)):
            t0 = time.perf_counter()
            fn(arg)
            times.append(time.perf_counter() - t0)
        out[f"{name} ms_per_face"] = round(statistics.median(times) * 1e3 / len(arg), 4)
    return out


def converted_weights(work: Path) -> Path:
    target = work / "weights"
    if not (target / "pfld17").exists():
        subprocess.run(
            [
                sys.executable,
                "-m",
                "weights_convert",
                "all",
                str(shared_path("weights")),
                str(target),
            ],
            check=True,
            stdout=subprocess.DEVNULL,
        )
    return target


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default=None, help="converted weights folder (with pfld17)")
    ap.add_argument("--work", default=None, help="keep the gallery and the runs here")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument(
        "--out",
        type=Path,
        default=Path(__file__).resolve().parent / "results" / "eval_pose.json",
    )
    ap.add_argument(
        "--parts",
        default="check,cost,names",
        help="comma-separated subset of check (part 1), cost (part 4), names (parts 2 and 3)",
    )
    args = ap.parse_args(argv)
    if shared_path("weights") is None:
        print("error: ../shared (JAXFACE_SHARED) not found", file=sys.stderr)
        return 2
    import jax

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.work) if args.work else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        weights = Path(args.weights) if args.weights else converted_weights(work)
        load_avg = [round(x, 2) for x in os.getloadavg()]
        result = {
            "command": "python experiments/eval_pose.py"
            + (" --quick" if args.quick else "")
            + (f" --parts {args.parts}" if args.parts != "check,cost,names" else ""),
            "jax": jax.__version__,
            "backend": jax.default_backend(),
            "load_average_at_start": load_avg,
        }
        parts = set(args.parts.split(","))
        if "check" in parts:
            t0 = time.perf_counter()
            faces = faces_and_landmarks(weights, check_images(args.quick))
            result["conversion_check"] = conversion_check(faces)
            result["conversion_check"]["elapsed_s"] = round(time.perf_counter() - t0, 1)
            print(json.dumps(result["conversion_check"], indent=1), flush=True)
        if "cost" in parts:
            result["cost"] = cost(weights, 10 if args.quick else 40)
            print(json.dumps(result["cost"], indent=1), flush=True)
        if "names" in parts:
            scales = [1.0] if args.quick else [1.0, 1 / 3]
            cams, gallery, runs, gallery_s = job_runs(weights, work, scales)
            result["gallery_build_s"] = round(gallery_s, 1)
            by_path = {str(folder): (person, boxes) for folder, person, boxes in cams}
            result["runs"] = []
            for scale, run_dir in runs.items():
                run_cams, rows = recognitions(run_dir)
                t1 = time.perf_counter()
                lm17 = pfld17_on_recognitions(weights, run_cams, rows)
                pfld_s = time.perf_counter() - t1
                sources = pose_sources(rows, lm17)
                labels = labelled(rows, by_path, run_cams)
                entry = {
                    "scale": round(scale, 4),
                    "recognitions": len(rows),
                    "pfld17_on_recognitions_s": round(pfld_s, 2),
                    "separation": separation(rows, labels, sources),
                    "names": names_with_quality(
                        run_dir, cams, gallery, rows, sources, [0.35, 0.44]
                    ),
                }
                result["runs"].append(entry)
                print(json.dumps(entry, indent=1), flush=True)
            gallery.close()
        result["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
