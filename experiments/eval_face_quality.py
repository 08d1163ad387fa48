"""Face quality from head pose: the nose-offset frontalness against the pose-based one, and the batch pass's yaw gate
on name votes, side by side on the same stored runs (docs/batch.md, "Face quality from head pose").

Two kinds of finished runs are read (no frame is decoded here; the runs are made once by the scripts that own them):

* **names**: the identity evaluation's 4 clips with its gallery, native and 1/3 scale, as
  ``experiments/eval_grouping.py --names --keep DIR`` (or ``experiments/eval_pose.py --work DIR``) leaves them:
  ``DIR/gallery.db``, ``DIR/run_1.000``, ``DIR/run_0.333``. Scored as eval_grouping's ``score_names`` (per labelled
  frame; false positives: faces outside the labelled box that carry a gallery name).
* **groups**: eval_grouping's no-gallery cameras (each clip's first and last third, plus hamilton's distractors) as
  ``experiments/eval_grouping.py --recognizers mobilefacenet --keep DIR`` leaves them: ``DIR/run_mobilefacenet``,
  ``DIR/run_mobilefacenet_s0.333``. Scored as eval_grouping's ``scores`` (BCubed and pairwise, tracks and faces).

Variants: frontalness ``offset`` / ``pose`` (jaxface.quality.FRONTALNESS_METHODS; the quality of every stored face
is recomputed from its stored score, size and points) x vote gate off / |yaw| > 45 degrees / the default gate (|yaw| > 60). Everything else is the
batch pass's default (unweighted votes, quality floor MIN_GROUP_QUALITY, groups take names from the run). Also the
cost of reading the evidence with each frontalness (what relabel pays per stored recognition), medians of repeats.

    python experiments/eval_face_quality.py --names-work DIR --groups-work DIR2 [--make] [--third-auto]
                                            [--weights W] [--out FILE] [--repeats N]

``--make`` makes the runs that are missing (the commands above), ``--third-auto`` also runs the job with its defaults
on the names cameras arriving at 1/3 (the automatic scale enlarges them). Without a work folder that part is
skipped. One command for everything on a quiet machine (about 15 min on 2 loaded cores):

    python experiments/eval_face_quality.py --names-work /tmp/fq_names --groups-work /tmp/fq_groups --make --third-auto
"""

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments import eval_grouping as eg  # noqa: E402
from experiments.identity_eval.data import load_clips  # noqa: E402
from jaxface import batch  # noqa: E402
from jaxface.trackstore import open_store, store_meta  # noqa: E402

VARIANTS = [
    ("offset", None),
    ("offset", 45.0),
    ("pose", None),
    ("pose", 45.0),
    ("pose", batch.VOTE_MAX_YAW),  # the default gate (60)
]


def _remap(cams, summary: dict):
    """Point the cameras' folders at the paths the run recorded (same folder names)."""
    paths = {Path(info["path"]).name: info["path"] for info in summary["cameras"].values()}
    return [(Path(paths.get(Path(c[0]).name, c[0])), *c[1:]) for c in cams]


def _evidence(run_dir: Path, method: str):
    db = open_store(run_dir)
    try:
        return batch.load_evidence(db, frontalness=method), store_meta(db)
    finally:
        db.close()


THIRD = "run_third_auto"


def third_auto_cameras(work: Path, clips):
    """The names cameras downscaled to 1/3 (INTER_AREA, PNG frames in ``work/third_cams``) with their label boxes
    scaled alike: frames that arrive small, so that the job's automatic scale (the default) enlarges them."""
    import cv2

    cams = []
    for clip in clips:
        folder = work / "third_cams" / f"{clip.person}_eval"
        made = folder.is_dir()
        folder.mkdir(parents=True, exist_ok=True)
        boxes = []
        for i in range(clip.eval_start, len(clip.frames)):
            if not made:
                image = cv2.imread(str(clip.frames[i]), cv2.IMREAD_COLOR)
                h, w = image.shape[:2]
                small = cv2.resize(
                    image, (round(w / 3), round(h / 3)), interpolation=cv2.INTER_AREA
                )
                cv2.imwrite(str(folder / f"{clip.frames[i].stem}.png"), small)
            boxes.append(np.asarray(clip.boxes[i], np.float64) / 3.0)
        cams.append((folder, clip.person, boxes))
    return cams


def make_third_auto(work: Path, weights) -> None:
    """The job with its default settings (automatic scale, online CSVs kept: final names are decided here) on
    :func:`third_auto_cameras`, into ``work/run_third_auto`` (kept: a later call reuses it)."""
    from jaxface.gallery import Gallery
    from jaxface.job.config import PipelineConfig
    from jaxface.job.sinks import DirectorySink
    from jaxface.pipeline import FacePipeline
    from jaxface.run import run_with_store

    run_dir = work / THIRD
    if (run_dir / "report.json").is_file():
        return
    cams = third_auto_cameras(work, load_clips())
    gallery = Gallery.open(work / "gallery.db")
    pipe = FacePipeline(gallery, weights, config=PipelineConfig())
    sink = DirectorySink(run_dir, checkpoint_every=100)
    t0 = time.perf_counter()
    report = run_with_store(pipe, [str(c[0]) for c in cams], sink, online=True, progress=False)
    report["wall_s"] = time.perf_counter() - t0
    (run_dir / "report.json").write_text(json.dumps(report, default=str))


def names_part(work: Path) -> list:
    from jaxface.gallery import Gallery

    clips = load_clips()
    with tempfile.TemporaryDirectory() as tmp:
        cams0 = eg.names_cameras(Path(tmp), clips)
    gallery = Gallery.open(work / "gallery.db")
    gallery_names = {n for n, _ in gallery.people()}
    out = []
    for run_dir in sorted(work.glob("run_*")):
        if not (run_dir / "report.json").is_file():
            continue
        summary = json.loads((run_dir / "summary.json").read_text())
        if run_dir.name == THIRD:
            cams = third_auto_cameras(work, clips)
        else:
            cams = _remap(cams0, summary)
        csv_tracks = batch.read_csv_tracks(run_dir, summary["cameras"])
        order = list(summary["cameras"])
        entry = {"run": run_dir.name, "variants": []}
        for method, gate in VARIANTS:
            ev, meta = _evidence(run_dir, method)
            d = batch.decide(
                ev,
                csv_tracks,
                gallery,
                eg.JOB_THRESHOLD,
                float(meta["group_threshold"]),
                order,
                False,
                batch.MIN_GROUP_QUALITY,
                name_groups=batch.NAME_GROUPS,
                max_yaw=gate,
            )
            labels = {k: v.identity for k, v in d.items()}
            r = eg.score_names(run_dir, cams, labels, gallery_names)
            r.pop("per_clip", None)
            votes = sum(len(e.yaw) for e in ev.values())
            gated = sum(1 for e in ev.values() for y in e.yaw if gate is not None and abs(y) > gate)
            entry["variants"].append(
                {"frontalness": method, "vote_max_yaw": gate, "votes": votes, "gated": gated, **r}
            )
        out.append(entry)
    gallery.close()
    return out


def groups_part(work: Path) -> list:
    with tempfile.TemporaryDirectory() as tmp:
        cams0 = eg.make_cameras(Path(tmp))
    out = []
    for run_dir in sorted(work.glob("run_mobilefacenet*")):
        summary = json.loads((run_dir / "summary.json").read_text())
        cams = _remap(cams0, summary)
        truth = eg.truths(run_dir, cams)
        csv_tracks = batch.read_csv_tracks(run_dir, summary["cameras"])
        order = list(summary["cameras"])
        entry = {"run": run_dir.name, "variants": []}
        for method in ("offset", "pose"):
            ev, meta = _evidence(run_dir, method)
            d = batch.decide(
                ev,
                csv_tracks,
                None,
                1.0,
                float(eg.THRESHOLDS_FROM_PHOTOS.get("mobilefacenet", meta["group_threshold"])),
                order,
                min_group_quality=batch.MIN_GROUP_QUALITY,
            )
            pred = {
                k: (v.identity if v.identity != batch.UNKNOWN else f"unknown:{k[0]}:{k[1]}")
                for k, v in d.items()
            }
            labelled = [k for k in pred if truth.get(k) is not None]
            entry["variants"].append(
                {
                    "frontalness": method,
                    "track_level": eg.scores(pred, truth, dict.fromkeys(pred, 1)),
                    "face_level": eg.scores(pred, truth, {k: csv_tracks.rows[k] for k in pred}),
                    "labelled_tracks_left_unknown": sum(
                        d[k].identity == batch.UNKNOWN for k in labelled
                    ),
                    "labelled_tracks": len(labelled),
                    "best_quality_of_labelled_tracks": sorted(
                        round(max(ev[k].quality), 3) for k in labelled if k in ev
                    ),
                }
            )
        out.append(entry)
    return out


def cost_part(run_dir: Path, repeats: int) -> dict:
    """What reading the evidence costs per stored recognition (what relabel pays), interleaved, medians: the whole
    load_evidence (with the pose), the vectorised pose alone on the same points (its share), and the per-face
    solvePnP (jaxface.pose.pose_from_5) that the vectorised form replaces; also on the points tiled 50 times (a
    larger store)."""
    import sqlite3

    from jaxface.pose import pose_from_5, pose_from_5_batch

    db = sqlite3.connect(run_dir / "tracks.db")
    pts = np.stack(
        [
            np.frombuffer(b, "<f4").reshape(5, 2)
            for (b,) in db.execute("SELECT landmarks FROM recognitions")
        ]
    ).astype(np.float64)
    db.close()
    big = np.tile(pts, (50, 1, 1))
    times = {
        "load_evidence": [],
        "pose_from_5_batch": [],
        "pose_from_5 (solvePnP)": [],
        "batch_x50": [],
    }
    pose_from_5(pts[:1])
    for _ in range(repeats):
        t0 = time.perf_counter()
        _evidence(run_dir, "pose")
        times["load_evidence"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        pose_from_5_batch(pts)
        times["pose_from_5_batch"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        pose_from_5(pts)
        times["pose_from_5 (solvePnP)"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        pose_from_5_batch(big)
        times["batch_x50"].append(time.perf_counter() - t0)
    n = len(pts)
    sizes = {"batch_x50": len(big)}
    return {
        "recognitions": n,
        "repeats": repeats,
        **{
            f"{k} ms_per_recognition": round(1e3 * statistics.median(t) / sizes.get(k, n), 4)
            for k, t in times.items()
        },
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--names-work", type=Path, default=None)
    ap.add_argument("--groups-work", type=Path, default=None)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument(
        "--third-auto",
        action="store_true",
        help="also run the job with its defaults on the names cameras arriving at 1/3 (automatic scale) "
        "into NAMES_WORK/run_third_auto (once; needs --weights or the default weights folder)",
    )
    ap.add_argument("--weights", default=None, help="converted weights folder")
    ap.add_argument(
        "--make",
        action="store_true",
        help="first make the runs that are missing in the work folders (eval_grouping's names runs and its "
        "mobilefacenet grouping runs at native and 1/3; minutes each)",
    )
    ap.add_argument("--out", type=Path, default=Path("experiments/results/eval_face_quality.json"))
    args = ap.parse_args(argv)
    out = {
        "command": "python experiments/eval_face_quality.py " + " ".join(sys.argv[1:]),
        "load_average_start": [round(x, 2) for x in os.getloadavg()],
    }
    if args.make:  # the runs, by the scripts that own them (skipped where they are already there)
        if (
            args.names_work is not None
            and not (args.names_work / "run_1.000" / "report.json").is_file()
        ):
            args.names_work.mkdir(parents=True, exist_ok=True)
            eg.names_eval(args.weights, args.names_work, [1.0, 1 / 3], [eg.JOB_THRESHOLD])
        if (
            args.groups_work is not None
            and not (args.groups_work / "run_mobilefacenet_s0.333" / "report.json").is_file()
        ):
            extra = ["--weights", args.weights] if args.weights else []
            eg.main(
                ["--recognizers", "mobilefacenet", "--keep", str(args.groups_work), *extra]
                + ["--out", str(args.groups_work / "eval_grouping.json")]
            )
    if args.names_work is not None:
        if args.third_auto:
            make_third_auto(args.names_work, args.weights)
        out["names"] = names_part(args.names_work)
        out["cost"] = cost_part(args.names_work / "run_1.000", args.repeats)
        for e in out["names"]:
            for v in e["variants"]:
                print(
                    f"names {e['run']:10s} {v['frontalness']:6s} gate {v['vote_max_yaw']} "
                    f"P {v['precision']:.3f} R {v['recall']:.3f} F {v['f']:.3f} "
                    f"wrong {v['wrong_name']} fp {v['false_positive']} gated {v['gated']}/{v['votes']}"
                )
    if args.groups_work is not None:
        out["groups"] = groups_part(args.groups_work)
        for e in out["groups"]:
            for v in e["variants"]:
                t, f = v["track_level"], v["face_level"]
                print(
                    f"groups {e['run']:28s} {v['frontalness']:6s} tracks BCubed P {t['bcubed_precision']:.3f} "
                    f"R {t['bcubed_recall']:.3f} F {t['bcubed_f']:.3f} pairwise F {t['pairwise_f']:.3f} | "
                    f"faces BCubed F {f['bcubed_f']:.3f} pairwise F {f['pairwise_f']:.3f} | "
                    f"left unknown {v['labelled_tracks_left_unknown']}/{v['labelled_tracks']}"
                )
    out["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(
        json.dumps(out.get("cost", {})), "load", out["load_average_start"], out["load_average_end"]
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
