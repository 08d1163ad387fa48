"""Do the rows SORT holds back before a track is confirmed help? (issue 11: the batch pass's early rows)

SORT reports a track only once it has ``min_hits`` (3) consecutive matches: its birth frame and the next two
matched frames are not reported (nor the frames after a re-acquisition until the streak is back). The job keeps
those boxes in the track store (``tentative``) and the batch pass adds the ones of tracks that got confirmed to the
CSVs, with the track's final name (``jaxface.batch.finalize(early_rows=True)``). This measures both effects:

* **Identity** (the identity evaluation's footage, protocol and scoring, docs/identity_eval.md): the 550 evaluated
  frames of the 4 YouTube Faces clips as 4 cameras of one job, its cached 16-person gallery, native and 1/3 scale.
  The job runs once per scale (store on, ``--online`` so that its CSVs keep the rows as written); then the batch pass
  runs on copies of the folder with and without the early rows, at the protocol's threshold 0.35 and the library's
  0.44. Scored per labelled face with ``experiments.identity_eval.scoring`` (P, R, F; labelled-only too).
* **Tracking** (MOTChallenge: the MOT15 sequences with ground truth here, TUD-Campus and TUD-Stadtmitte, with their
  public detections; MOT17-13 has no det.txt here):
  SORT as the job runs it, scored with ``experiments/mot_eval.py`` (CLEAR-MOT MOTA, IDF1): the reported rows, and
  the reported rows plus the held-back rows of confirmed tracks.

    python experiments/eval_early_rows.py [--weights DIR] [--scales 1,1/3] [--no-mot] [--no-identity]
"""

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.identity_eval.__main__ import open_gallery, parse_scales  # noqa: E402
from experiments.identity_eval.data import load_clips  # noqa: E402
from experiments.identity_eval.protocol import Models  # noqa: E402
from experiments.identity_eval.scoring import Prediction, score_all  # noqa: E402
from jaxface._shared import shared_path  # noqa: E402

THRESHOLDS = (0.35, 0.44)


def _cameras(tmp: Path, clips) -> list[Path]:
    """The evaluated part of every clip (after its enrolment tenth) as a frame folder of symlinks."""
    out = []
    for clip in clips:
        folder = tmp / clip.person
        folder.mkdir()
        for i, p in enumerate(clip.frames[clip.eval_start :]):
            (folder / f"{i:05d}{p.suffix}").symlink_to(p.resolve())
        out.append(folder)
    return out


def _predictions(run: Path, clips, folders) -> list[list[list[Prediction]]]:
    summary = json.loads((run / "summary.json").read_text())
    by_path = {info["path"]: info["csv"] for info in summary["cameras"].values()}
    out = []
    for clip, folder in zip(clips, folders):
        frames = [[] for _ in range(len(clip.eval_boxes()))]
        for line in (run / by_path[str(folder)]).read_text().splitlines():
            f = line.split(",")
            x, y, w, h = (float(v) for v in f[2:6])
            frames[int(f[0]) - 1].append(Prediction((x, y, x + w, y + h), f[10]))
        out.append(frames)
    return out


def _score(run: Path, clips, folders) -> dict:
    s = score_all([(c.eval_boxes(), c.person) for c in clips], _predictions(run, clips, folders))
    t = s["total"].to_json()
    return {k: t[k] for k in t} | {"rows": sum(1 for _ in _all_rows(run))}


def _all_rows(run: Path):
    for p in sorted(run.glob("*.csv")):
        yield from p.read_text().splitlines()


def identity(weights, scales, log=print) -> dict:
    from jaxface.batch import finalize
    from jaxface.gallery import Gallery
    from jaxface.job.config import PipelineConfig
    from jaxface.job.sinks import DirectorySink
    from jaxface.run import run_with_store

    clips = load_clips()
    models = Models(weights)
    gallery, ginfo = open_gallery(clips, models, distractors=True, fresh=False, log=log)
    out = {
        "gallery": {"path": Path(gallery.path).name, "people": len(gallery.people())},
        "runs": [],
    }
    with tempfile.TemporaryDirectory(prefix="eval_early_rows_") as tmp:
        tmp = Path(tmp)
        folders = _cameras(tmp, clips)
        for scale in scales:
            run = tmp / f"job_{scale:.3f}"
            cfg = PipelineConfig(scale=scale, threshold=THRESHOLDS[0])
            pipe = models.pipeline(gallery, cfg)
            sink = DirectorySink(run, checkpoint_every=100)
            t0 = time.perf_counter()
            report = run_with_store(
                pipe, [str(f) for f in folders], sink, online=True, progress=False
            )
            wall = time.perf_counter() - t0
            assert report["status"] == "complete", report
            entry = {
                "scale": scale,
                "job_wall_s": round(wall, 1),
                "store_s": report.get("store_s"),
                "online_as_written": _score(run, clips, folders),
                "thresholds": [],
            }
            import sqlite3

            db = sqlite3.connect(run / "tracks.db")
            entry["tentative_boxes"] = db.execute("SELECT count(*) FROM tentative").fetchone()[0]
            db.close()
            for t in THRESHOLDS:
                row = {"threshold": t}
                for variant, early in (("final", False), ("final_early_rows", True)):
                    copy = tmp / f"{run.name}_{t}_{variant}"
                    shutil.copytree(run, copy)
                    g = Gallery.open(gallery.path, models.recognizer.identity)
                    t0 = time.perf_counter()
                    info = finalize(copy, g, t, early_rows=early)
                    g.close()
                    row[variant] = _score(copy, clips, folders) | {
                        "early_rows": info["early_rows"],
                        "batch_pass_s": round(time.perf_counter() - t0, 3),
                    }
                    shutil.rmtree(copy)
                entry["thresholds"].append(row)
                log(f"scale {scale:.3f} t {t}: {json.dumps(row)}")
            out["runs"].append(entry)
    gallery.close()
    return out


# ---- MOTChallenge ------------------------------------------------------------------------------------------------
def mot(log=print) -> dict:
    import jax

    import tracking
    from experiments.mot_eval import clean_ground_truth, evaluate
    from tracking import motio

    root = shared_path("data", "mot15")
    if root is None:
        return {"skipped": "../shared/data/mot15 not found"}
    config = tracking.SortConfig(max_tracks=128, max_detections=128)
    seqs, totals = [], {"sort": {}, "sort_early_rows": {}}
    for seq in sorted(p for p in root.iterdir() if (p / "gt.txt").is_file()):
        det = motio.read_detections(seq / "det.txt")
        boxes, scores, valid = motio.pad_sequences([det], config.max_detections)
        o = jax.device_get(tracking.run_sequence(config, boxes, scores, valid))
        reported = o.reported[:, 0] & o.alive[:, 0]
        confirmed = set(np.unique(o.ids[:, 0][reported]).tolist())
        held = o.alive[:, 0] & ~o.reported[:, 0] & (o.det_index[:, 0] >= 0)
        held &= np.isin(o.ids[:, 0], list(confirmed))
        gt = clean_ground_truth(motio.read_mot_rows(seq / "gt.txt"))

        def rows(mask, o=o):
            f, s = np.nonzero(mask)
            b = o.boxes_xyxy[:, 0][f, s].astype(np.float64)
            return np.column_stack(
                [f + 1, o.ids[:, 0][f, s], b[:, 0], b[:, 1], b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]]
            )

        entry = {
            "sequence": seq.name,
            "frames": int(det.num_frames),
            "held_back_rows": int(held.sum()),
        }
        for name, mask in (("sort", reported), ("sort_early_rows", reported | held)):
            m = evaluate(gt, rows(mask))
            entry[name] = {k: m[k] for k in ("mota", "idf1", "fp", "fn", "idsw", "num_hyp")}
            for k in ("num_gt", "fp", "fn", "idsw", "idtp", "num_hyp"):
                totals[name][k] = totals[name].get(k, 0) + int(m[k])
        seqs.append(entry)
        log(json.dumps(entry))
    for t in totals.values():  # overall, as MOTChallenge sums counts over sequences
        t["mota"] = round(1 - (t["fn"] + t["fp"] + t["idsw"]) / t["num_gt"], 4)
        t["idf1"] = round(2 * t["idtp"] / (t["num_gt"] + t["num_hyp"]), 4)
    return {
        "config": "SortConfig defaults (max_age 1, min_hits 3, IoU 0.3)",
        "sequences": seqs,
        "total": totals,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--scales", default="1,1/3", type=parse_scales)
    ap.add_argument("--no-mot", action="store_true")
    ap.add_argument("--no-identity", action="store_true")
    ap.add_argument(
        "--out",
        type=Path,
        default=Path(__file__).resolve().parent / "results" / "eval_early_rows.json",
    )
    args = ap.parse_args(argv)
    result = {
        "command": "python experiments/eval_early_rows.py " + " ".join(argv or sys.argv[1:]),
        "load_average_before": subprocess.run(
            ["uptime"], capture_output=True, text=True
        ).stdout.strip(),
    }
    if not args.no_mot:
        result["mot15"] = mot()
    if not args.no_identity:
        result["identity"] = identity(args.weights, args.scales)
    result["load_average_after"] = subprocess.run(
        ["uptime"], capture_output=True, text=True
    ).stdout.strip()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1, default=str))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
