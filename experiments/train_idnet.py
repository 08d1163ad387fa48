"""Train the identity network on MOT17-13 (train identities) and the YouTube Faces clips, and the data it trains on.

Reproduce the shipped run (2 vCPU, about 22 minutes; resumes if started again with the same --out)::

    MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=4294967296 \
    nohup python -m experiments.train_idnet --out /work/weights/idnet/run1 --max-minutes 22 \
        > /tmp/train_idnet.log 2>&1 &

The data are built in memory (below); params and checkpoints go to ``--out`` (outside the repository): ``ckpt/``
orbax checkpoints, ``idnet/`` the export that :func:`jaxface.models.idnet.load_idnet` reads. A summary (with the
training log) is written to ``experiments/results/train_idnet.json``. ``--dataset-out FILE`` only writes the data, as
the TrackData ``.npz`` that ``jaxface train-idnet --dataset FILE`` (``python -m jaxface.idnet_train``) reads.

The data (nothing derived from them is written inside the repository: ``--dataset-out`` goes wherever it is told,
for example ``/work/weights/idnet/cache/track_data.npz``).

MOT17-13 (``../shared/data/mot17/MOT17-13``): the 750 frames of ``video_960x540.h265`` decoded with OpenCV (BGR) and
the ground truth of ``gt.txt`` (full 1920x1080 resolution, 1-based pixels) mapped to the video: ``x / 2`` after
subtracting 1. Only pedestrian rows (class 1 with confidence 1) are used; they are the person mask's boxes. The 110
identities are split by identity with a seeded permutation (:func:`split_identities`): the test identities keep their
boxes in the training frames (as unlabelled people in the person mask, label -1, never a sample of the loss), so
their pixels can appear in training windows, but no identity label of theirs is ever used.

YouTube Faces (``../shared/data/youtube_faces``): each clip is one person, with a face box per frame. The box is turned
into a body box (:func:`jaxface.ops.partmaps.face_to_body_boxes`, clipped to the 320x240 frame) and given five
landmarks placed in the face box at the ArcFace template's relative positions (the clips carry no landmarks; this is an
approximation), so training also sees the face part-map source. All four clips are training identities.
"""

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from experiments._common import RESULTS
from jaxface._shared import shared_path
from jaxface.idnet_train import (
    TrackData,
    TrainConfig,
    add_training_arguments,
    save_track_data,
    train,
    validate_track_data,
)
from jaxface.models.idnet import IdNetConfig

MOT17_SEQ = ("data", "mot17", "MOT17-13")
YTF_DIR = ("data", "youtube_faces")
# gt.txt is at 1920x1080; the shared video at 960x540.
MOT17_SCALE = 0.5
DEFAULT_TEST_FRACTION = 1 / 3
DEFAULT_SPLIT_SEED = 13
# ArcFace's 112x112 five-point template (insightface), as fractions of the crop: used to place approximate landmarks
# in the YouTube Faces boxes.
ARCFACE_TEMPLATE_112 = np.asarray(
    [
        [38.2946, 51.6963],
        [73.5318, 51.5014],
        [56.0252, 71.7366],
        [41.5493, 92.3655],
        [70.7299, 92.2041],
    ],
    np.float32,
)


def _require(parts: tuple[str, ...]) -> Path:
    path = shared_path(*parts)
    if path is None:
        raise FileNotFoundError(
            f"expected {'/'.join(parts)} in the shared folder (JAXFACE_SHARED or ../shared)"
        )
    return path


def read_mot17_video(path: Path | None = None, max_frames: int | None = None) -> np.ndarray:
    """All frames of MOT17-13's half-resolution video: (750, 540, 960, 3) uint8 BGR."""
    import cv2

    path = path or _require(MOT17_SEQ) / "video_960x540.h265"
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise RuntimeError(f"cv2.VideoCapture could not open {path}")
    frames = []
    while max_frames is None or len(frames) < max_frames:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    if not frames:
        raise RuntimeError(f"cv2.VideoCapture decoded no frame from {path}")
    return np.stack(frames)


def read_mot17_gt(path: Path | None = None) -> dict[str, np.ndarray]:
    """Pedestrian ground truth of MOT17-13 in video pixels.

    Returns:
        dict of (M,) arrays ``frame`` (0-based video frame index), ``identity``, ``visibility`` and ``box_xyxy``
        (M, 4) in pixels of the 960x540 video.
    """
    path = path or _require(MOT17_SEQ) / "gt.txt"
    gt = np.loadtxt(path, delimiter=",", ndmin=2)
    keep = (gt[:, 7] == 1) & (gt[:, 6] == 1)
    gt = gt[keep]
    left, top, w, h = (gt[:, 2] - 1.0), (gt[:, 3] - 1.0), gt[:, 4], gt[:, 5]
    box = np.stack([left, top, left + w, top + h], axis=-1) * MOT17_SCALE
    return {
        "frame": gt[:, 0].astype(np.int64) - 1,
        "identity": gt[:, 1].astype(np.int64),
        "visibility": gt[:, 8].astype(np.float32),
        "box_xyxy": box.astype(np.float32),
    }


def split_identities(
    identities: np.ndarray,
    test_fraction: float = DEFAULT_TEST_FRACTION,
    seed: int = DEFAULT_SPLIT_SEED,
) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split of the unique identities into (train, test), both sorted."""
    if not 0 < test_fraction < 1:
        raise ValueError(f"test_fraction: expected in (0, 1), received {test_fraction}")
    ids = np.unique(identities)
    perm = np.random.default_rng(seed).permutation(ids)
    n_test = int(round(test_fraction * len(ids)))
    return np.sort(perm[n_test:]), np.sort(perm[:n_test])


def read_youtube_faces(root: Path | None = None) -> list[dict]:
    """The YouTube Faces clips: per clip the person name, frames (N, 240, 320, 3) uint8 BGR and face boxes (N, 4)."""
    import cv2

    root = root or _require(YTF_DIR)
    clips = []
    for person_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        for label_file in sorted(person_dir.glob("*.labeled_faces.txt")):
            frames, boxes = [], []
            for line in label_file.read_text().splitlines():
                fields = line.strip().split(",")
                if len(fields) < 6:
                    continue
                rel = (
                    fields[0].replace("\\", "/").split("/", 1)[1]
                )  # "<person>\<clip>\<file>" -> "<clip>/<file>"
                image = cv2.imread(str(person_dir / rel))
                if image is None:
                    continue
                cx, cy, w, h = (float(v) for v in fields[2:6])
                frames.append(image)
                boxes.append([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
            if frames:
                clips.append(
                    {
                        "name": person_dir.name,
                        "clip": label_file.name.split(".")[0],
                        "frames": np.stack(frames),
                        "face_xyxy": np.asarray(boxes, np.float32),
                    }
                )
    return clips


def template_landmarks(face_xyxy: np.ndarray) -> np.ndarray:
    """Five approximate landmarks (RetinaFace order) for (N, 4) face boxes from the ArcFace template: (N, 5, 2)."""
    rel = ARCFACE_TEMPLATE_112 / 112.0
    wh = face_xyxy[:, None, 2:] - face_xyxy[:, None, :2]
    return (face_xyxy[:, None, :2] + rel[None] * wh).astype(np.float32)


def face_to_body_np(
    face_xyxy: np.ndarray,
    frame_hw: tuple[int, int],
    width_factor: float = 3.0,
    height_factor: float = 7.0,
) -> np.ndarray:
    """numpy twin of :func:`jaxface.ops.partmaps.face_to_body_boxes`, clipped to the frame."""
    cx = 0.5 * (face_xyxy[:, 0] + face_xyxy[:, 2])
    w = face_xyxy[:, 2] - face_xyxy[:, 0]
    h = face_xyxy[:, 3] - face_xyxy[:, 1]
    top = face_xyxy[:, 1]
    body = np.stack(
        [cx - 0.5 * width_factor * w, top, cx + 0.5 * width_factor * w, top + height_factor * h], -1
    )
    body[:, [0, 2]] = np.clip(body[:, [0, 2]], 0, frame_hw[1])
    body[:, [1, 3]] = np.clip(body[:, [1, 3]], 0, frame_hw[0])
    return body.astype(np.float32)


def build_track_data(
    *,
    test_fraction: float = DEFAULT_TEST_FRACTION,
    split_seed: int = DEFAULT_SPLIT_SEED,
    min_visibility: float = 0.3,
    min_height: float = 12.0,
    youtube_faces: bool = True,
    max_frames: int | None = None,
) -> tuple[TrackData, dict]:
    """Training data: MOT17-13 with the test identities unlabelled, plus the YouTube Faces clips.

    Args:
        test_fraction, split_seed: the identity split (:func:`split_identities`).
        min_visibility: MOT rows below this visibility are not drawn as samples (they stay in the person mask).
        min_height: ... nor rows lower than this many video pixels.
        youtube_faces: add the four YouTube Faces clips as extra training identities.
        max_frames: decode only the first frames of the video (tests).

    Returns:
        ``(data, info)``; info records the split (``train_ids``, ``test_ids``) and counts.
    """
    frames = read_mot17_video(max_frames=max_frames)
    gt = read_mot17_gt()
    inside = gt["frame"] < len(frames)
    gt = {k: v[inside] for k, v in gt.items()}
    train_ids, test_ids = split_identities(read_mot17_gt()["identity"], test_fraction, split_seed)
    is_train = np.isin(gt["identity"], train_ids)
    height = gt["box_xyxy"][:, 3] - gt["box_xyxy"][:, 1]
    m = len(gt["frame"])
    groups = [frames]
    row_group = [np.zeros(m, np.int64)]
    row_frame = [gt["frame"]]
    row_box = [gt["box_xyxy"]]
    row_id = [np.where(is_train, gt["identity"], -1)]
    row_ok = [is_train & (gt["visibility"] >= min_visibility) & (height >= min_height)]
    row_lmk = [np.zeros((m, 5, 2), np.float32)]
    row_has = [np.zeros(m, bool)]
    info = {
        "mot17_frames": int(len(frames)),
        "train_ids": [int(i) for i in train_ids],
        "test_ids": [int(i) for i in test_ids],
        "split_seed": split_seed,
        "test_fraction": test_fraction,
        "mot17_train_samples": int(row_ok[0].sum()),
        "youtube_faces": [],
    }
    if youtube_faces:
        clips = read_youtube_faces()
        by_size: dict[tuple[int, int], list] = {}
        for label, clip in enumerate(clips, start=1000):
            by_size.setdefault(clip["frames"].shape[1:3], []).append((label, clip))
        for size, members in by_size.items():
            group = len(groups)
            offset = 0
            stack = []
            for label, clip in members:
                n = len(clip["frames"])
                stack.append(clip["frames"])
                row_group.append(np.full(n, group, np.int64))
                row_frame.append(np.arange(offset, offset + n, dtype=np.int64))
                row_box.append(face_to_body_np(clip["face_xyxy"], size))
                row_id.append(np.full(n, label, np.int64))
                row_ok.append(np.ones(n, bool))
                row_lmk.append(template_landmarks(clip["face_xyxy"]))
                row_has.append(np.ones(n, bool))
                info["youtube_faces"].append(
                    {"label": label, "name": clip["name"], "clip": clip["clip"], "frames": n}
                )
                offset += n
            groups.append(np.concatenate(stack))
    data = TrackData(
        frames=tuple(groups),
        row_group=np.concatenate(row_group),
        row_frame=np.concatenate(row_frame),
        row_box_xyxy=np.concatenate(row_box).astype(np.float32),
        row_identity=np.concatenate(row_id),
        row_anchor_ok=np.concatenate(row_ok),
        row_landmarks5=np.concatenate(row_lmk),
        row_has_landmarks=np.concatenate(row_has),
    )
    validate_track_data(data)
    return data, info


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--out",
        default="/work/weights/idnet/run1",
        help="run folder (default /work/weights/idnet/run1)",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=3000,
        help="total steps (default 3000; --max-minutes usually stops first)",
    )
    p.add_argument(
        "--max-minutes", type=float, default=22.0, help="wall-time limit in minutes (default 22)"
    )
    add_training_arguments(p, learning_rate=1e-3)  # the shipped run's rate (the library's is lower)
    p.add_argument("--no-youtube-faces", action="store_true", help="train on MOT17-13 only")
    p.add_argument("--fresh", action="store_true", help="start over instead of resuming")
    p.add_argument(
        "--test-fraction",
        type=float,
        default=DEFAULT_TEST_FRACTION,
        help=f"fraction of MOT17-13 identities held out (default {DEFAULT_TEST_FRACTION:.3f})",
    )
    p.add_argument(
        "--split-seed",
        type=int,
        default=DEFAULT_SPLIT_SEED,
        help=f"identity split seed (default {DEFAULT_SPLIT_SEED})",
    )
    p.add_argument(
        "--dataset-out",
        default=None,
        metavar="FILE",
        help="only write the training data to this .npz (outside the repository; for jaxface train-idnet) and stop",
    )
    p.add_argument(
        "--summary",
        default=str(RESULTS / "train_idnet.json"),
        help="where to write the run summary (default experiments/results/train_idnet.json)",
    )
    args = p.parse_args(argv)

    t0 = time.perf_counter()
    data, info = build_track_data(
        test_fraction=args.test_fraction,
        split_seed=args.split_seed,
        youtube_faces=not args.no_youtube_faces,
    )
    if args.dataset_out is not None:
        path = save_track_data(args.dataset_out, data)
        print(
            f"wrote {path}: {info['mot17_train_samples']} MOT17 samples of {len(info['train_ids'])} identities, "
            f"{len(info['test_ids'])} held out; {len(info['youtube_faces'])} YouTube Faces clips"
        )
        return 0
    print(
        f"data built in {time.perf_counter() - t0:.1f} s: {info['mot17_train_samples']} MOT17 samples, "
        f"{len(info['train_ids'])} train / {len(info['test_ids'])} test identities",
        flush=True,
    )
    tcfg = TrainConfig(
        learning_rate=args.lr,
        margin=args.margin,
        ids_per_batch=args.ids_per_batch,
        samples_per_id=args.samples_per_id,
        window_hw=tuple(args.window),
    )
    icfg = IdNetConfig.thesis() if args.preset == "thesis" else IdNetConfig.tiny()
    log_lines = []

    def log(line: str) -> None:
        log_lines.append(line)
        print(line, flush=True)

    t1 = time.perf_counter()
    state = train(
        data,
        args.out,
        idnet_config=icfg,
        train_config=tcfg,
        steps=args.steps,
        max_minutes=args.max_minutes,
        meta={"data": info},
        log=log,
        fresh=args.fresh,
    )
    wall = time.perf_counter() - t1
    records = [json.loads(s) for s in log_lines if s.startswith("{")]
    summary = {
        "out": str(Path(args.out).absolute()),
        "steps": int(state.step),
        "train_wall_s": round(wall, 1),
        "train_config": dataclasses.asdict(tcfg),
        "idnet_config": icfg.to_dict(),
        "split": {k: info[k] for k in ("train_ids", "test_ids", "split_seed", "test_fraction")},
        "youtube_faces": info["youtube_faces"],
        "first_log": records[0] if records else None,
        "last_log": records[-1] if records else None,
        "log": records,
        "command": "python -m experiments.train_idnet "
        + " ".join(argv if argv is not None else sys.argv[1:]),
    }
    Path(args.summary).parent.mkdir(parents=True, exist_ok=True)
    Path(args.summary).write_text(json.dumps(summary, indent=2))
    print(
        f"done: {summary['steps']} steps in {wall / 60:.1f} min; params in {args.out}/idnet",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
