"""Recognition on real people: verification and open-set identification on ``../shared/data/identities/``.

    python -m experiments.eval_recognition [--weights DIR] [--splits 50] [--video-frames 8] [--out FILE.json]

Data: 12 named people (1-11 photos each) and ``unknown/`` (14 single photos of 14 other people). Every photo is run
through the detector (RetinaFace, min score 0.5, photos scaled to at most 640 px on a 640x640 canvas so that one
compiled shape serves all of them); the largest detected face is taken as the photo's person (recorded per photo),
aligned from the full-resolution photo with its five landmarks, and embedded by each recogniser.

Verification: every pair of photos; genuine = same named person, impostor = different people (every unknown photo
is its own person). AUC (Mann-Whitney), TAR at FAR = 1 % and 0.1 %, the equal error rate and the thresholds there.

Supplementary (``--video-frames``): labelled frames of the 4 YouTube Faces clips (other people, 320x240 video) as
extra strangers: verification recomputed with them (genuine pairs then include frames of one clip) and, in the
open-set runs, their false-accept rate against each gallery, reported on its own.

Open-set identification, repeated over ``--splits`` random splits (seeded): enrol max(1, n // 2) photos of each
named person, probe with the rest and with all unknown photos. At each threshold: accuracy on known probes (named
correctly with similarity >= threshold), false-accept rate on unknown probes (given any name), and open-set accuracy
(known probes named correctly plus unknown probes rejected, over all probes). The default threshold of a variant is
chosen on the 0.01 grid: among the thresholds with the best mean open-set accuracy, those with the lowest video-stranger
false-accept rate, and of these the middle one (the largest margin to both kinds of error).

``mobilefacenet512`` holds random weights (see ../shared/README.md): it runs as a chance-level control, not as a
variant with a threshold to choose.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from experiments._common import RESULTS

CANVAS = 640
DEFAULT_VARIANTS = ("mobilefacenet", "mobilefacenet_xiaoccer", "mobilefacenet512")
CONTROL = {"mobilefacenet512": "random weights (chance-level control)"}
THRESHOLDS = np.round(np.arange(0.0, 1.0001, 0.01), 2)


def list_photos(root: Path) -> list[tuple[str, Path]]:
    from jaxface.video import IMAGE_SUFFIXES

    out = []
    for person in sorted(p for p in root.iterdir() if p.is_dir()):
        for photo in sorted(person.iterdir()):
            if photo.suffix.lower() in IMAGE_SUFFIXES:
                out.append((person.name, photo))
    return out


def list_video_frames(root: Path, per_clip: int) -> list[tuple[str, Path, tuple[float, float]]]:
    """``per_clip`` evenly spaced labelled frames of each YouTube Faces clip: (person, frame path, labelled centre)."""
    out = []
    for person in sorted(p for p in root.iterdir() if p.is_dir()):
        for labels in sorted(person.glob("*.labeled_faces.txt")):
            rows = [
                line.strip().split(",") for line in labels.read_text().splitlines() if line.strip()
            ]
            for row in [
                rows[i] for i in np.linspace(0, len(rows) - 1, per_clip).round().astype(int)
            ]:
                rel = Path(*row[0].replace("\\", "/").split("/")[1:])
                out.append((person.name, person / rel, (float(row[2]), float(row[3]))))
    return out


def detect_main_faces(detector, photos, min_score: float = 0.5, centres=None):
    """Per photo: (image, landmarks (5, 2) of the largest face, box, score, number of faces) or None."""
    from jaxface.images import read_image

    images = [read_image(path)[0] for _, path in photos]
    results = []
    for start in range(0, len(images), detector.batch_size):
        chunk = images[start : start + detector.batch_size]
        canvas = np.zeros((detector.batch_size, CANVAS, CANVAS, 3), np.uint8)
        sizes = np.zeros((detector.batch_size, 2), np.int32)
        scales = []
        import cv2

        for i, image in enumerate(chunk + [chunk[-1]] * (detector.batch_size - len(chunk))):
            scale = min(1.0, CANVAS / max(image.shape[:2]))
            small = (
                image
                if scale == 1.0
                else cv2.resize(
                    image,
                    (round(image.shape[1] * scale), round(image.shape[0] * scale)),
                    interpolation=cv2.INTER_AREA,
                )
            )
            canvas[i, : small.shape[0], : small.shape[1]] = small
            sizes[i] = small.shape[:2]
            scales.append(small.shape[1] / image.shape[1])
        out = detector.detect_arrays(canvas, sizes, min_score)
        boxes, scores, lms, valid = (
            np.asarray(v) for v in (out.boxes, out.scores, out.landmarks, out.valid)
        )
        for i, image in enumerate(chunk):
            v = valid[i]
            if not v.any():
                results.append(None)
                continue
            b, s, lm = boxes[i][v] / scales[i], scores[i][v], lms[i][v] / scales[i]
            if centres is None:  # the largest face
                j = int(np.argmax((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])))
            else:  # the face nearest the labelled centre
                cx, cy = centres[start + i]
                j = int(
                    np.argmin(
                        np.hypot(0.5 * (b[:, 0] + b[:, 2]) - cx, 0.5 * (b[:, 1] + b[:, 3]) - cy)
                    )
                )
            results.append((image, lm[j], b[j], float(s[j]), int(v.sum())))
    return results


def roc_auc(genuine, impostor) -> float:
    """Mann-Whitney AUC with ties counted half: P(genuine score > impostor score); NaN when either is empty."""
    if len(genuine) == 0 or len(impostor) == 0:
        return float("nan")
    scores = np.concatenate([genuine, impostor]).astype(np.float64)
    order = scores.argsort(kind="mergesort")
    ranks = np.empty(len(scores), np.float64)
    sorted_scores = scores[order]
    i = 0
    while i < len(scores):  # average ranks over ties
        j = i
        while j + 1 < len(scores) and sorted_scores[j + 1] == sorted_scores[i]:
            j += 1
        ranks[order[i : j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    rank_sum = ranks[: len(genuine)].sum()
    return float(
        (rank_sum - len(genuine) * (len(genuine) + 1) / 2) / (len(genuine) * len(impostor))
    )


def tar_at_far(genuine, impostor, far: float):
    """(TAR, threshold): the smallest threshold whose impostor accept rate (score >= t) is <= far."""
    candidates = np.unique(np.concatenate([impostor, genuine, [1.0 + 1e-6]]))
    for t in candidates:
        if np.mean(impostor >= t) <= far:
            return float(np.mean(genuine >= t)), float(t)
    return 0.0, float(candidates[-1])


def equal_error_rate(genuine, impostor):
    """(EER, threshold) on the 0.01 threshold grid: where the false-reject and false-accept rates meet."""
    frr = np.array([np.mean(genuine < t) for t in THRESHOLDS])
    far = np.array([np.mean(impostor >= t) for t in THRESHOLDS])
    i = int(np.argmin(np.abs(frr - far)))
    return float(0.5 * (frr[i] + far[i])), float(THRESHOLDS[i])


def verification(emb, labels):
    sims = emb @ emb.T
    iu = np.triu_indices(len(labels), 1)
    a, b = labels[iu[0]], labels[iu[1]]
    same = (a == b) & (a != "unknown")
    scores = sims[iu]
    genuine, impostor = scores[same], scores[~same]
    tar1, t1 = tar_at_far(genuine, impostor, 0.01)
    tar01, t01 = tar_at_far(genuine, impostor, 0.001)
    eer, eer_t = equal_error_rate(genuine, impostor)
    return {
        "pairs_genuine": int(len(genuine)),
        "pairs_impostor": int(len(impostor)),
        "auc": round(roc_auc(genuine, impostor), 5),
        "tar_at_far_1pct": round(tar1, 4),
        "threshold_at_far_1pct": round(t1, 4),
        "tar_at_far_0.1pct": round(tar01, 4),
        "threshold_at_far_0.1pct": round(t01, 4),
        "eer": round(eer, 4),
        "eer_threshold": eer_t,
        "genuine_mean": round(float(genuine.mean()), 4),
        "impostor_mean": round(float(impostor.mean()), 4),
        "genuine_scores": [round(float(x), 4) for x in genuine],
        "impostor_scores": [round(float(x), 4) for x in impostor],
    }


def open_set(emb, labels, splits: int, seed: int = 0, extra_unknown=None):
    """Open-set identification over random splits; ``extra_unknown`` (V, D) embeddings of other strangers (video
    frames) are probed too and reported on their own (``video_stranger_false_accept``), outside the accuracies."""
    rng = np.random.default_rng(seed)
    video_fa = []
    names = sorted(set(labels) - {"unknown"})
    unknown_idx = np.flatnonzero(labels == "unknown")
    acc_known, far_unknown, acc_open, rank1 = [], [], [], []
    for _ in range(splits):
        gallery, probes = [], []
        for name in names:
            idx = rng.permutation(np.flatnonzero(labels == name))
            k = max(1, len(idx) // 2)
            gallery += list(idx[:k])
            probes += list(idx[k:])
        gallery, probes = np.array(gallery), np.array(probes)
        g_emb, g_lab = emb[gallery], labels[gallery]
        all_probes = np.concatenate([probes, unknown_idx])
        sims = emb[all_probes] @ g_emb.T
        best = sims.argmax(axis=1)
        best_sim = sims[np.arange(len(all_probes)), best]
        best_name = g_lab[best]
        truth = labels[all_probes]
        is_known = truth != "unknown"
        right_name = best_name == truth
        rank1.append(float(right_name[is_known].mean()))
        accept = best_sim[:, None] >= THRESHOLDS[None, :]  # (P, T)
        known_ok = (accept & right_name[:, None])[is_known].mean(axis=0)
        unknown_fa = accept[~is_known].mean(axis=0)
        open_ok = ((accept & right_name[:, None]) | (~accept & ~is_known[:, None])).mean(axis=0)
        acc_known.append(known_ok)
        far_unknown.append(unknown_fa)
        acc_open.append(open_ok)
        if extra_unknown is not None and len(extra_unknown):
            best_video = (extra_unknown @ g_emb.T).max(axis=1)
            video_fa.append((best_video[:, None] >= THRESHOLDS[None, :]).mean(axis=0))
    acc_known, far_unknown, acc_open = (
        np.mean(x, axis=0) for x in (acc_known, far_unknown, acc_open)
    )
    video = np.mean(video_fa, axis=0) if video_fa else np.full(len(THRESHOLDS), np.nan)
    best = acc_open.max()
    plateau = np.flatnonzero(acc_open >= best - 1e-9)
    if (
        video_fa
    ):  # within the best plateau, prefer thresholds that also reject the video strangers best
        low = video[plateau].min()
        plateau = plateau[video[plateau] <= low + 1e-9]
    chosen = int(plateau[len(plateau) // 2])
    table = [
        {
            "threshold": float(t),
            "known_accuracy": round(float(k), 4),
            "unknown_false_accept": round(float(f), 4),
            "open_set_accuracy": round(float(o), 4),
            "video_stranger_false_accept": round(float(v), 4),
        }
        for t, k, f, o, v in zip(THRESHOLDS, acc_known, far_unknown, acc_open, video)
    ]
    return {
        "splits": splits,
        "seed": seed,
        "known_probes_per_split": int(len(probes)),
        "unknown_probes": int(len(unknown_idx)),
        "enrolled_per_split": int(len(gallery)),
        "rank1_accuracy_no_threshold": round(float(np.mean(rank1)), 4),
        "best_threshold": float(THRESHOLDS[chosen]),
        "best_plateau": [float(THRESHOLDS[plateau[0]]), float(THRESHOLDS[plateau[-1]])],
        "at_best": table[chosen],
        "at_0.35": table[int(np.flatnonzero(THRESHOLDS == 0.35)[0])],
        "table": table,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--weights", type=Path, default=None, help="weights directory (default: the per-user one)"
    )
    parser.add_argument(
        "--data",
        type=Path,
        default=None,
        help="identities folder (default: ../shared/data/identities)",
    )
    parser.add_argument(
        "--variants", nargs="+", default=list(DEFAULT_VARIANTS), help="converted recognisers"
    )
    parser.add_argument(
        "--splits", type=int, default=50, help="random enrol/probe splits (default: 50)"
    )
    parser.add_argument(
        "--video-frames",
        type=int,
        default=8,
        help="frames per YouTube Faces clip used as extra strangers (0: none; default: 8)",
    )
    parser.add_argument("--out", type=Path, default=RESULTS / "eval_recognition.json")
    args = parser.parse_args(argv)

    from experiments._common import machine
    from jaxface._shared import shared_path
    from jaxface.detector import FaceDetector
    from jaxface.recognizer import Recognizer
    from jaxface.weights import default_weights_dir

    weights = args.weights or default_weights_dir()
    data = args.data or shared_path("data", "identities")
    if data is None or not Path(data).is_dir():
        print(
            "error: identities folder not found (set JAXFACE_SHARED or pass --data)",
            file=sys.stderr,
        )
        return 2
    t0 = time.time()
    photos = list_photos(Path(data))
    detector = FaceDetector(weights, "retinaface")
    faces = detect_main_faces(detector, photos)
    t_detect = time.time() - t0
    kept = [(name, path, f) for (name, path), f in zip(photos, faces) if f is not None]
    photo_records = [
        {
            "person": name,
            "photo": path.name,
            "faces": f[4] if f else 0,
            "box": [round(float(v), 1) for v in f[2]] if f else None,
            "score": round(f[3], 4) if f else None,
        }
        for (name, path), f in zip(photos, faces)
    ]
    labels = np.array([name for name, _, _ in kept])
    video_root = shared_path("data", "youtube_faces")
    video = []
    if args.video_frames and video_root is not None:
        frames = list_video_frames(Path(video_root), args.video_frames)
        found = detect_main_faces(
            detector, [(n, p) for n, p, _ in frames], centres=[c for _, _, c in frames]
        )
        video = [(n, p, f) for (n, p, _), f in zip(frames, found) if f is not None]
        print(
            f"{len(frames)} video frames of {len({n for n, _, _ in frames})} other people, {len(video)} with a "
            "face",
            flush=True,
        )
    video_labels = np.array([f"video:{n}" for n, _, _ in video])
    print(
        f"{len(photos)} photos, {len(kept)} with a face ({sum(1 for f in faces if f and f[4] > 1)} with several: "
        f"largest taken), detection {t_detect:.0f} s",
        flush=True,
    )
    results = {
        "machine": machine(),
        "data": str(data),
        "detector": "retinaface (min score 0.5, canvas 640)",
        "face_choice": "largest detected face per photo",
        "photos": photo_records,
        "num_named_photos": int((labels != "unknown").sum()),
        "num_unknown_photos": int((labels == "unknown").sum()),
        "num_people": int(len(set(labels) - {"unknown"})),
        "video_strangers": {
            "source": "youtube_faces (320x240 frames)",
            "frames_per_clip": args.video_frames,
            "faces": int(len(video)),
            "people": sorted({n for n, _, _ in video}),
        },
        "variants": {},
    }
    for variant in args.variants:
        rec = Recognizer(weights, variant)
        crops = np.stack([rec.align_image(f[0], f[1][None])[0] for _, _, f in kept])
        emb = rec.embed_aligned(crops)
        video_emb = (
            rec.embed_aligned(np.stack([rec.align_image(f[0], f[1][None])[0] for _, _, f in video]))
            if video
            else np.zeros((0, emb.shape[1]), np.float32)
        )
        ver = verification(emb, labels)
        ver_video = verification(
            np.concatenate([emb, video_emb]), np.concatenate([labels, video_labels])
        )
        for key in ("genuine_scores", "impostor_scores"):
            ver_video.pop(key)
        ident = open_set(emb, labels, args.splits, extra_unknown=video_emb)
        results["variants"][variant] = {
            "model": rec.config.name,
            "weights_sha256": rec.identity["weights_sha256"],
            "note": CONTROL.get(variant, "published trained weights"),
            "verification": ver,
            "verification_with_video_frames": ver_video,
            "open_set": ident,
        }
        print(
            f"{variant:24s} AUC {ver['auc']:.4f}  TAR@FAR1% {ver['tar_at_far_1pct']:.3f} "
            f"(t={ver['threshold_at_far_1pct']:.3f})  EER {ver['eer']:.3f}  rank-1 "
            f"{ident['rank1_accuracy_no_threshold']:.3f}  best t {ident['best_threshold']:.2f}: known acc "
            f"{ident['at_best']['known_accuracy']:.3f}, unknown FA {ident['at_best']['unknown_false_accept']:.3f}, "
            f"open-set acc {ident['at_best']['open_set_accuracy']:.3f}",
            flush=True,
        )
    results["seconds"] = round(time.time() - t0, 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
