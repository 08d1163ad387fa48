"""What time segments change against one unsegmented run (docs/scale.md, "Time segments").

    python -m experiments.eval_segments [--weights DIR] [--out experiments/results/eval_segments.json]
                                        [--settings 50:10,100:10,100:25,200:25] [--no-identity] [--no-mot]

* **Tracking only** (SORT, float32, default parameters): the 11 MOT15 training sequences (public detections) and
  MOT17-13 (detections made from its ground truth: pedestrians with visibility >= 0.3, 10 % dropped and boxes
  jittered by 2 % of their size, seed 0; the shared folder has no detection file for it), each run whole and cut
  into segments of N frames with K frames of overlap (``N:K`` in ``--settings``), the segments tracked
  independently (as parallel streams of one batch) and stitched by ``tracking.stitch``. MOTA / IDF1 / IDsw against
  the ground truth where there is one (TUD-Campus, TUD-Stadtmitte, MOT17-13), and for every sequence the rows and
  ids that differ from the whole run (``tracking.stitch.compare_tracks``: id switches added per boundary).
* **Identity** (the job, ``jaxface.scale.segments.run_segmented``): the identity evaluation's footage (the 4 YouTube Faces
  clips after their enrolment tenth, as 4 cameras; gallery: 3 enrolment frames per clip + identities/), native
  size, default settings and final names; P / R / F per labelled frame (``experiments/eval_grouping.py`` rules),
  whole against segmented, and the rows whose names or ids differ.

Results go to one JSON file; the machine's load average is recorded with them.
"""

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from experiments._common import RESULTS
from jaxface._shared import shared_path
from tracking.metrics import evaluate
from tracking.stitch import Part, TrackRows, chain_parts, compare_tracks, merge_rows

DEFAULT_OUT = RESULTS / "eval_segments.json"
MOT15 = (
    "ADL-Rundle-6",
    "ADL-Rundle-8",
    "ETH-Bahnhof",
    "ETH-Pedcross2",
    "ETH-Sunnyday",
    "KITTI-13",
    "KITTI-17",
    "PETS09-S2L1",
    "TUD-Campus",
    "TUD-Stadtmitte",
    "Venice-2",
)


def parse_settings(text: str) -> list[tuple[int, int]]:
    out = []
    for item in text.split(","):
        n, k = item.split(":")
        out.append((int(n), int(k)))
    return out


# ---- tracking only -------------------------------------------------------------------------------------------------
def mot17_detections(seed: int = 0):
    """(frames, boxes xyxy, scores) made from MOT17-13's ground truth (full resolution), and the ground truth rows."""
    gt = np.loadtxt(shared_path("data", "mot17", "MOT17-13", "gt.txt"), delimiter=",")
    gt = gt[(gt[:, 7] == 1) & (gt[:, 6] == 1)]  # pedestrians, not ignored
    rng = np.random.default_rng(seed)
    det = gt[(gt[:, 8] >= 0.3) & (rng.random(len(gt)) >= 0.1)]
    wh = det[:, 4:6]
    jitter = rng.normal(0.0, 0.02, (len(det), 4)) * np.concatenate([wh, wh], axis=1)
    boxes = np.concatenate([det[:, 2:4], det[:, 2:4] + wh], axis=1) + jitter
    order = np.argsort(det[:, 0], kind="stable")
    return det[order, 0].astype(np.int64), boxes[order], np.ones(len(det)), gt


def load_sequences() -> list[dict]:
    from tracking.motio import read_detections, read_mot_rows

    seqs = []
    for name in MOT15:
        folder = shared_path("data", "mot15", name)
        if folder is None:
            continue
        det = read_detections(folder / "det.txt")
        gt = read_mot_rows(folder / "gt.txt") if (folder / "gt.txt").is_file() else None
        seqs.append(
            {
                "name": name,
                "frames": det.frames,
                "boxes": det.boxes_xyxy,
                "scores": det.scores,
                "num_frames": det.num_frames,
                "gt": gt,
            }
        )
    if shared_path("data", "mot17", "MOT17-13") is not None:
        frames, boxes, scores, gt = mot17_detections()
        seqs.append(
            {
                "name": "MOT17-13 (gt-derived detections)",
                "frames": frames,
                "boxes": boxes,
                "scores": scores,
                "num_frames": 750,
                "gt": gt,
            }
        )
    return seqs


def _streams(pieces, d: int, length: int):
    """Padded (F, S, D) inputs: piece s = (seq, start, stop) runs frames [start, stop) (0-based) of its sequence."""
    boxes = np.zeros((length, len(pieces), d, 4))
    scores = np.zeros((length, len(pieces), d))
    valid = np.zeros((length, len(pieces), d), bool)
    for s, (seq, start, stop) in enumerate(pieces):
        keep = (seq["frames"] > start) & (seq["frames"] <= stop)
        f = seq["frames"][keep] - 1 - start
        slot = np.arange(len(f)) - np.searchsorted(f, f, side="left")
        boxes[f, s, slot] = seq["boxes"][keep]
        scores[f, s, slot] = seq["scores"][keep]
        valid[f, s, slot] = True
    return boxes, scores, valid


def _track(pieces, d: int, max_tracks: int = 64):
    """SORT over every piece as one stream of one batch: per piece the reported rows, frames 1-based absolute."""
    import jax

    import tracking

    length = max(stop - start for _, start, stop in pieces)
    boxes, scores, valid = _streams(pieces, d, length)
    config = tracking.SortConfig(max_tracks=max_tracks, max_detections=d, dtype="float32")
    t0 = time.perf_counter()
    out = jax.device_get(tracking.run_sequence(config, boxes, scores, valid))
    elapsed = time.perf_counter() - t0
    rows = []
    for s, (_, start, stop) in enumerate(pieces):
        f, t = np.nonzero(out.reported[:, s])
        keep = f < stop - start
        f, t = f[keep], t[keep]
        rows.append(TrackRows.of(f + start + 1, out.ids[f, s, t], out.boxes_xyxy[f, s, t]))
    return rows, elapsed


def _plan(total: int, n: int, k: int) -> list[tuple[int, int, int, int]]:
    """(start, stop, own_start, own_stop), 0-based, as jaxface.scale.segments.plan_segments plans them (align 1)."""
    bounds = list(range(0, total, n)) + [total]
    if len(bounds) > 2 and bounds[-1] - bounds[-2] <= k:
        del bounds[-2]
    return [
        (0 if i == 0 else bounds[i] - k, bounds[i + 1], bounds[i], bounds[i + 1])
        for i in range(len(bounds) - 1)
    ]


def _ltwh(rows: TrackRows) -> np.ndarray:
    b = rows.boxes
    return np.column_stack(
        [rows.frames, rows.ids, b[:, 0], b[:, 1], b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]]
    )


def _metrics(gt, rows: TrackRows) -> dict:
    m = evaluate(gt, _ltwh(rows))
    return {
        "mota": round(100 * m["mota"], 2),
        "idf1": round(100 * m["idf1"], 2),
        "idsw": m["idsw"],
        "fp": m["fp"],
        "fn": m["fn"],
    }


def mot_eval(settings, log=print) -> dict:
    seqs = load_sequences()
    d = max(int(np.bincount(s["frames"]).max()) for s in seqs)
    d = -(-d // 8) * 8
    whole, whole_s = _track([(s, 0, s["num_frames"]) for s in seqs], d)
    log(f"whole: {len(seqs)} sequences tracked in {whole_s:.1f} s (with compile)")
    result = {"sequences": [s["name"] for s in seqs], "max_detections": d, "settings": []}
    for n, k in settings:
        pieces, owner = [], []
        for i, s in enumerate(seqs):
            for start, stop, own_start, own_stop in _plan(s["num_frames"], n, k):
                pieces.append((s, start, stop))
                owner.append((i, start, own_start, own_stop, stop == s["num_frames"]))
        rows, elapsed = _track(pieces, d)
        per_seq = []
        totals = {
            "boundaries": 0,
            "added_id_switches": 0,
            "rows_only_whole": 0,
            "rows_only_segmented": 0,
        }
        for i, s in enumerate(seqs):
            parts = [
                Part(r, start + 1, own_start + 1, None if last else own_stop + 1)
                for r, (j, start, own_start, own_stop, last) in zip(rows, owner)
                if j == i
            ]
            merged = merge_rows(parts, chain_parts(parts))
            cmp = compare_tracks(whole[i], merged)
            entry = {
                "sequence": s["name"],
                "frames": s["num_frames"],
                "segments": len(parts),
                "boundaries": len(parts) - 1,
                "rows_whole": len(whole[i].frames),
                "rows_segmented": len(merged.frames),
                "rows_only_whole": cmp["only_reference"],
                "rows_only_segmented": cmp["only_other"],
                "max_box_deviation_px": cmp["max_box_deviation"],
                "added_id_switches": cmp["added_id_switches"],
                "ids_joined": len(cmp["id_joins"]),
            }
            if s["gt"] is not None:
                entry["whole"] = _metrics(s["gt"], whole[i])
                entry["segmented"] = _metrics(s["gt"], merged)
            per_seq.append(entry)
            totals["boundaries"] += entry["boundaries"]
            totals["added_id_switches"] += entry["added_id_switches"]
            totals["rows_only_whole"] += entry["rows_only_whole"]
            totals["rows_only_segmented"] += entry["rows_only_segmented"]
        totals["added_id_switches_per_boundary"] = round(
            totals["added_id_switches"] / max(totals["boundaries"], 1), 3
        )
        result["settings"].append(
            {
                "segment_frames": n,
                "overlap": k,
                "tracking_s": round(elapsed, 2),
                **totals,
                "per_sequence": per_seq,
            }
        )
        log(
            f"N={n} K={k}: {totals['boundaries']} boundaries, {totals['added_id_switches']} id switches added "
            f"({totals['added_id_switches_per_boundary']} per boundary), rows only whole/segmented "
            f"{totals['rows_only_whole']}/{totals['rows_only_segmented']}"
        )
        for e in per_seq:
            if "whole" in e:
                log(
                    f"  {e['sequence']}: MOTA {e['whole']['mota']} -> {e['segmented']['mota']}, IDF1 "
                    f"{e['whole']['idf1']} -> {e['segmented']['idf1']}, IDsw {e['whole']['idsw']} -> "
                    f"{e['segmented']['idsw']}"
                )
    return result


# ---- identity ------------------------------------------------------------------------------------------------------
def _csv_rows(path: Path):
    import csv

    frames, ids, boxes, names = [], [], [], []
    with open(path, encoding="utf-8") as f:
        for fields in csv.reader(f):
            left, top, w, h = (float(v) for v in fields[2:6])
            frames.append(int(fields[0]))
            ids.append(int(fields[1]))
            boxes.append((left, top, left + w, top + h))
            names.append(fields[10])
    return TrackRows.of(frames, ids, np.asarray(boxes).reshape(-1, 4)), names


def identity_eval(weights, settings, tmp: Path, log=print) -> dict:
    from experiments.eval_grouping import csv_labels, names_cameras, names_gallery, score_names
    from experiments.identity_eval.data import load_clips
    from jaxface.gallery import Gallery
    from jaxface.pipeline import FacePipeline
    from jaxface.run import run_to_directory
    from jaxface.scale.local import run_segmented

    clips = load_clips()
    cams = names_cameras(tmp, clips)
    t0 = time.perf_counter()
    gallery = names_gallery(tmp / "gallery.db", clips, weights)
    gallery.close()
    log(f"gallery built in {time.perf_counter() - t0:.1f} s")
    gallery = Gallery.open(tmp / "gallery.db")
    names = {n for n, _ in gallery.people()}
    pipe = FacePipeline(gallery, weights)
    inputs = [str(c[0]) for c in cams]
    runs = []
    t0 = time.perf_counter()
    report = run_to_directory(pipe, inputs, tmp / "whole", progress=False)
    whole_wall = time.perf_counter() - t0
    whole = score_names(tmp / "whole", cams, csv_labels(tmp / "whole"), names)
    log(
        f"whole: F {whole['f']} (P {whole['precision']}, R {whole['recall']}) in {whole_wall:.1f} s"
    )
    summary = json.loads((tmp / "whole" / "summary.json").read_text())
    out = {
        "cameras": {c: info["path"].rsplit("/", 1)[-1] for c, info in summary["cameras"].items()},
        "frames": {c: info["frames_expected"] for c, info in summary["cameras"].items()},
        "whole": {
            **whole,
            "wall_s": round(whole_wall, 1),
            "camera_frames": report["camera_frames"],
        },
        "segmented": runs,
    }
    for n, k in settings:
        folder = tmp / f"seg_{n}_{k}"
        t0 = time.perf_counter()
        rep = run_segmented(pipe, inputs, folder, segment_frames=n, overlap=k, progress=False)
        wall = time.perf_counter() - t0
        score = score_names(folder, cams, csv_labels(folder), names)
        diffs = {}
        for cam in summary["cameras"]:
            (a, na), (b, nb) = (
                _csv_rows(tmp / "whole" / f"{cam}.csv"),
                _csv_rows(folder / f"{cam}.csv"),
            )
            cmp = compare_tracks(a, b, reference_labels=na, other_labels=nb)
            diffs[cam] = {
                key: cmp[key]
                for key in (
                    "rows",
                    "matched",
                    "only_reference",
                    "only_other",
                    "only_reference_frames",
                    "only_other_frames",
                    "max_box_deviation",
                    "added_id_switches",
                    "id_joins",
                    "label_differences",
                    "label_difference_frames",
                )
            }
        boundaries = sum(1 for b in rep["boundaries"])
        runs.append(
            {
                "segment_frames": n,
                "overlap": k,
                **score,
                "wall_s": round(wall, 1),
                "segments": len(rep["segments"]),
                "boundaries": boundaries,
                "added_id_switches": sum(d["added_id_switches"] for d in diffs.values()),
                "label_differences": sum(d["label_differences"] for d in diffs.values()),
                "errors": rep["errors"],
                "rows_that_differ": diffs,
            }
        )
        log(
            f"N={n} K={k}: F {score['f']} (P {score['precision']}, R {score['recall']}), {boundaries} boundaries, "
            f"{runs[-1]['added_id_switches']} id switches added, {runs[-1]['label_differences']} rows with "
            f"another name, {wall:.1f} s"
        )
    gallery.close()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--weights", default=None, help="converted weights (default: $JAXFACE_WEIGHTS or the cache)"
    )
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p.add_argument(
        "--settings", type=parse_settings, default=parse_settings("50:10,100:10,100:25,200:25")
    )
    p.add_argument(
        "--identity-settings",
        type=parse_settings,
        default=parse_settings("50:15,100:25"),
        help="N:K for the identity part (clips of 60-200 evaluated frames)",
    )
    p.add_argument("--no-identity", action="store_true")
    p.add_argument("--no-mot", action="store_true")
    args = p.parse_args(argv)
    from jaxface.weights import default_weights_dir

    weights = args.weights or default_weights_dir()
    result = {
        "load_average_before": list(os.getloadavg()),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    if not args.no_mot:
        result["tracking"] = mot_eval(args.settings)
    if not args.no_identity:
        with tempfile.TemporaryDirectory(prefix="eval_segments_") as tmp:
            result["identity"] = identity_eval(weights, args.identity_settings, Path(tmp))
    result["load_average_after"] = list(os.getloadavg())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1, default=str))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
