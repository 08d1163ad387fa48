"""Rank-1/5/10 re-identification on the held-out MOT17-13 identities: trained vs untrained identity network.

Reproduce (after ``experiments/train_idnet.py``; about 10 minutes on 2 vCPU)::

    MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=4294967296 \
    python -m experiments.eval_idnet --weights /work/weights/idnet/run1 --out experiments/results/eval_idnet.json

Protocol (written into the JSON as well):

* identities: the test part of the seeded identity split recorded with the trained params (37 of the 110 MOT17-13
  pedestrian identities; never a training label);
* frames: every ``--frame-step``-th frame of the 960x540 video (optionally resized by ``--scale``), run whole through
  :func:`jaxface.models.idnet.idnet_embed` with every pedestrian box of the frame (train and test people alike) as a
  box slot, so the person mask and the read-out are those the pipeline would use;
* samples: test-identity boxes with visibility >= ``--min-visibility`` and at least ``--min-height`` video pixels high;
* gallery / query: each identity's samples are split in time at its median frame; the earlier half is the gallery,
  the later half the queries (identities with fewer than two of either are dropped). The camera moves through the
  street, so the two halves differ in scale, viewpoint and background, much as the thesis's PRW cameras do;
* ranking: each query is scored against each gallery identity by the smallest squared distance to that identity's
  gallery samples; rank-k is the fraction of queries whose identity is among the k best. Chance is k / identities.

Baselines in the same run: the untrained network (same architecture, random initialisation, seed 0) and a colour
histogram of each box (HSV, 8x8x8 bins, L2-normalised; no network), to show what the network adds over colour.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from experiments import train_idnet
from experiments._common import RESULTS


def select_samples(
    gt: dict, test_ids: np.ndarray, frames: np.ndarray, min_visibility: float, min_height: float
) -> np.ndarray:
    """Indices of gt rows that are evaluation samples."""
    height = gt["box_xyxy"][:, 3] - gt["box_xyxy"][:, 1]
    return np.flatnonzero(
        np.isin(gt["identity"], test_ids)
        & np.isin(gt["frame"], frames)
        & (gt["visibility"] >= min_visibility)
        & (height >= min_height)
    )


def split_gallery_query(frames: np.ndarray, identity: np.ndarray, min_each: int = 2):
    """Per identity: samples before its median frame go to the gallery, the rest are queries."""
    gallery, query = [], []
    for ident in np.unique(identity):
        idx = np.flatnonzero(identity == ident)
        idx = idx[np.argsort(frames[idx], kind="stable")]
        half = len(idx) // 2
        g, q = idx[:half], idx[half:]
        if len(g) >= min_each and len(q) >= min_each:
            gallery.append(g)
            query.append(q)
    return (
        np.concatenate(gallery) if gallery else np.zeros(0, int),
        np.concatenate(query) if query else np.zeros(0, int),
    )


def cmc(
    embeddings: np.ndarray,
    identity: np.ndarray,
    gallery: np.ndarray,
    query: np.ndarray,
    ranks=(1, 5, 10),
) -> dict:
    """Rank-k accuracies of the queries against the gallery identities (min distance over each identity's samples)."""
    g_ids = np.unique(identity[gallery])
    q = embeddings[query]
    g = embeddings[gallery]
    d = ((q[:, None, :] - g[None, :, :]) ** 2).sum(-1)  # (Q, G)
    per_id = np.stack([d[:, identity[gallery] == i].min(axis=1) for i in g_ids], axis=1)  # (Q, I)
    true = np.searchsorted(g_ids, identity[query])
    true_d = per_id[np.arange(len(query)), true]
    rank = (per_id < true_d[:, None]).sum(axis=1)  # 0 = first
    out = {f"rank{k}": float(np.mean(rank < k)) for k in ranks}
    out.update({f"chance_rank{k}": min(1.0, k / len(g_ids)) for k in ranks})
    out.update(
        {
            "queries": int(len(query)),
            "gallery_samples": int(len(gallery)),
            "identities": int(len(g_ids)),
        }
    )
    return out


def colour_histograms(frames_by_index: dict, frame: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    import cv2

    out = np.zeros((len(frame), 512), np.float32)
    for i, (f, b) in enumerate(zip(frame, boxes)):
        img = frames_by_index[int(f)]
        x1, y1 = max(int(b[0]), 0), max(int(b[1]), 0)
        x2, y2 = min(int(np.ceil(b[2])), img.shape[1]), min(int(np.ceil(b[3])), img.shape[0])
        crop = img[y1 : max(y2, y1 + 1), x1 : max(x2, x1 + 1)]
        hsv = cv2.cvtColor(crop, cv2.COLOR_BGR2HSV)
        h = cv2.calcHist([hsv], [0, 1, 2], None, [8, 8, 8], [0, 180, 0, 256, 0, 256]).reshape(-1)
        out[i] = h / max(np.linalg.norm(h), 1e-12)
    return out


def embed_frames(
    params,
    config,
    video: np.ndarray,
    gt: dict,
    frames: np.ndarray,
    scale: float,
    batch: int,
    max_boxes: int,
) -> tuple[dict, float]:
    """Embeddings of every pedestrian box of the given frames: {gt row index: (D,)}, and the network seconds."""
    import cv2
    import jax.numpy as jnp

    from jaxface.models.idnet import idnet_embed

    h, w = video.shape[1:3]
    size = (int(round(w * scale)), int(round(h * scale)))
    out = {}
    seconds = 0.0
    for start in range(0, len(frames), batch):
        chunk = frames[start : start + batch]
        imgs = np.zeros((batch, size[1], size[0], 3), np.uint8)
        boxes = np.zeros((batch, max_boxes, 4), np.float32)
        valid = np.zeros((batch, max_boxes), bool)
        rows = []
        for c, f in enumerate(chunk):
            img = video[f]
            imgs[c] = img if scale == 1.0 else cv2.resize(img, size, interpolation=cv2.INTER_AREA)
            r = np.flatnonzero(gt["frame"] == f)[:max_boxes]
            boxes[c, : len(r)] = gt["box_xyxy"][r] * scale
            valid[c, : len(r)] = True
            rows.append(r)
        t = time.perf_counter()
        emb = np.asarray(
            idnet_embed(params, config, jnp.asarray(imgs), jnp.asarray(boxes), jnp.asarray(valid))
        )
        seconds += time.perf_counter() - t
        for c, r in enumerate(rows):
            for k, row in enumerate(r):
                out[int(row)] = emb[c, k]
    return out, seconds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description="Rank-k re-identification on held-out MOT17-13 identities."
    )
    p.add_argument(
        "--weights", default="/work/weights/idnet/run1", help="trained run or export folder"
    )
    p.add_argument("--out", default=str(RESULTS / "eval_idnet.json"), help="result JSON")
    p.add_argument(
        "--frame-step", type=int, default=3, help="evaluate every n-th frame (default 3)"
    )
    p.add_argument(
        "--scales",
        type=float,
        nargs="+",
        default=[1.0, 2 / 3],
        help="frame scales relative to 960x540 (default 1.0 and 0.667 = 640x360)",
    )
    p.add_argument(
        "--min-visibility",
        type=float,
        default=0.5,
        help="sample visibility threshold (default 0.5)",
    )
    p.add_argument(
        "--min-height",
        type=float,
        default=20.0,
        help="sample height in 960x540 pixels (default 20)",
    )
    p.add_argument("--batch", type=int, default=4, help="frames per network call (default 4)")
    p.add_argument(
        "--max-boxes",
        type=int,
        default=40,
        help="box slots per frame (default 40; MOT17-13 has <= 32)",
    )
    args = p.parse_args(argv)

    import jax

    from jaxface.models.idnet import init_idnet, load_idnet

    params, config = load_idnet(args.weights)
    meta_path = Path(args.weights) / "idnet" / "idnet.json"
    meta_path = meta_path if meta_path.is_file() else Path(args.weights) / "idnet.json"
    meta = json.loads(meta_path.read_text()).get("meta", {})
    data_info = meta.get("data", {})
    video = train_idnet.read_mot17_video()
    gt = train_idnet.read_mot17_gt()
    if data_info.get("test_ids"):
        test_ids = np.asarray(data_info["test_ids"])
    else:
        test_ids = train_idnet.split_identities(gt["identity"])[1]
    frames = np.arange(0, len(video), args.frame_step)
    samples = select_samples(gt, test_ids, frames, args.min_visibility, args.min_height)
    frames = np.unique(gt["frame"][samples])
    gallery, query = split_gallery_query(gt["frame"][samples], gt["identity"][samples])
    ident = gt["identity"][samples]
    print(
        f"{len(samples)} samples of {len(np.unique(ident))} test identities in {len(frames)} frames; "
        f"{len(gallery)} gallery / {len(query)} query",
        flush=True,
    )

    networks = {"trained": params, "untrained": init_idnet(config, jax.random.key(0))}
    results = {}
    for scale in args.scales:
        key = f"{int(round(960 * scale))}x{int(round(540 * scale))}"
        results[key] = {}
        for name, prm in networks.items():
            t = time.perf_counter()
            emb_by_row, net_s = embed_frames(
                prm, config, video, gt, frames, scale, args.batch, args.max_boxes
            )
            emb = np.stack([emb_by_row[int(r)] for r in samples])
            res = cmc(emb, ident, gallery, query)
            res["network_seconds"] = round(net_s, 1)
            res["wall_seconds"] = round(time.perf_counter() - t, 1)
            results[key][name] = res
            print(key, name, {k: res[k] for k in ("rank1", "rank5", "rank10")}, flush=True)
    hist = colour_histograms(
        {int(f): video[f] for f in frames}, gt["frame"][samples], gt["box_xyxy"][samples]
    )
    results["colour_histogram_960x540"] = cmc(hist, ident, gallery, query)
    print(
        "colour histogram",
        {k: results["colour_histogram_960x540"][k] for k in ("rank1", "rank5", "rank10")},
    )

    record = {
        "weights": str(Path(args.weights).absolute()),
        "trained_steps": meta.get("step"),
        "train_config": meta.get("train_config"),
        "idnet_config": config.to_dict(),
        "protocol": {
            "dataset": "MOT17-13 (shared video_960x540.h265 + gt.txt, pedestrians: class 1, conf 1)",
            "test_ids": [int(i) for i in test_ids],
            "frame_step": args.frame_step,
            "min_visibility": args.min_visibility,
            "min_height_px_960x540": args.min_height,
            "gallery_query": "per identity, samples before its median frame = gallery, the rest = queries",
            "distance": "squared Euclidean of L2-normalised embeddings; per gallery identity the minimum",
            "samples": int(len(samples)),
            "frames": int(len(frames)),
        },
        "results": results,
        "thesis_reference": {"rank1": 0.608, "dataset": "PRW, 134 test identities (thesis table)"},
        "command": "python -m experiments.eval_idnet "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "jax_version": jax.__version__,
        "device": str(jax.devices()[0]),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(record, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
