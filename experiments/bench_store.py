"""Memory over a long run, and what the track store and the batch pass cost (issue 11).

Builds a long camera from a real clip: the hamilton clip (``../shared/data/videos/fr_short_hamilton_clip.mp4``, 275
frames, 640x360) decoded once into JPEG frames in a temporary folder, then a frame folder of ``--frames`` symlinks
that loops over them (2,200 by default: 8 passes, 73 s of footage at 29.97 fps). Each pass starts new tracks, so the
store keeps growing as on real footage.

The job runs in a child process (``FacePipeline.run``, what ``jaxface track`` runs), once with the store (default
batch pass) and once without it (``store=False``: online names, no ``tracks.db``), one after the other,
``--repeats`` times each, with a one-person gallery so that both runs recognise the same faces (``--no-gallery``:
the run without the store then embeds no face at all, the one with it every face, for grouping). The parent samples
the child's RSS (psutil) every 0.5 s with the frame the job has reached (the last line of its CSV). Reported per
run: RSS at 10 / 25 / 50 / 75 / 100 % of the frames (and its growth per 1,000 frames between 25 % and 100 %), the
peak during the batch pass, wall time, and from the job's own timings the store's share: ``store_s``
(recognitions, thumbnails, tentative boxes, commits during the job) + the whole batch pass (``finalize`` timed
around the call, report page included), over the job's ``elapsed_s`` + the batch pass. The child also reports what
the store's sink keeps in RAM per track.

    python -m experiments.bench_store [--frames 2200] [--repeats 1] [--gallery FILE | --no-gallery] [--weights DIR]

Results: ``experiments/results/bench_store.json``.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from experiments._common import RESULTS


def build_frames(tmp: Path, frames: int) -> Path:
    import cv2

    from jaxface._shared import shared_path

    video = shared_path("data", "videos", "fr_short_hamilton_clip.mp4")
    if video is None:
        raise SystemExit("../shared/data/videos/fr_short_hamilton_clip.mp4 not found")
    src = tmp / "src"
    src.mkdir()
    cap = cv2.VideoCapture(str(video))
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        cv2.imwrite(str(src / f"{n:04d}.jpg"), frame, [cv2.IMWRITE_JPEG_QUALITY, 95])
        n += 1
    cap.release()
    long = tmp / "hamilton_long"
    long.mkdir()
    for i in range(frames):
        (long / f"{i:06d}.jpg").symlink_to(src / f"{i % n:04d}.jpg")
    return long


def one_person_gallery(path: Path, folder: Path, weights) -> Path:
    """Lin-Manuel Miranda, the largest face of frame 130 (as tests/batch/test_batch_pass.py enrols him): both runs then
    recognise the same faces, so the runs with and without the store differ by the store only."""
    from jaxface.detector import FaceDetector
    from jaxface.gallery import Gallery
    from jaxface.images import read_image
    from jaxface.recognizer import Recognizer

    image = read_image(sorted(folder.iterdir())[130])[0]
    det = FaceDetector(weights).detect([image])[0]
    k = int(np.argmax((det.boxes[:, 2] - det.boxes[:, 0]) * (det.boxes[:, 3] - det.boxes[:, 1])))
    rec = Recognizer(weights)
    g = Gallery.create(path, rec.identity)
    g.add_photo("lin_manuel_miranda", rec.embed_image(image, det.landmarks[k : k + 1])[0], "130")
    g.close()
    return path


def _last_frame(out: Path) -> int:
    best = 0
    for csv in out.glob("*.csv"):
        try:
            with open(csv, "rb") as f:
                f.seek(max(0, os.path.getsize(csv) - 4096))
                tail = f.read().splitlines()
            if tail:
                best = max(best, int(tail[-1].split(b",", 1)[0]))
        except (OSError, ValueError):
            pass
    return best


def run_child(folder: Path, out: Path, store: bool, args) -> dict:
    import psutil

    cmd = [sys.executable, "-m", "experiments.bench_store", "--child", str(folder), str(out)]
    cmd += ["--child-store" if store else "--child-no-store"]
    if args.weights:
        cmd += ["--weights", args.weights]
    if args.gallery:
        cmd += ["--gallery", args.gallery]
    t0 = time.perf_counter()
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    proc = psutil.Process(child.pid)
    samples = []  # (seconds, rss MiB, frame reached, job finished)
    while child.poll() is None:
        try:
            rss = proc.memory_info().rss / 2**20
        except psutil.Error:
            break
        done = (out / "summary.json").is_file() and '"complete"' in _read(out / "summary.json")
        samples.append((round(time.perf_counter() - t0, 2), round(rss, 1), _last_frame(out), done))
        time.sleep(0.5)
    stdout, _ = child.communicate()
    wall = time.perf_counter() - t0
    if child.returncode != 0:
        raise SystemExit(f"the job failed (exit {child.returncode}): {stdout[-2000:]}")
    info = json.loads(stdout.strip().splitlines()[-1])
    total = args.frames
    during = [s for s in samples if not s[3]]

    def at(fraction):
        want = fraction * total
        hits = [s for s in during if s[2] >= want]
        return hits[0][1] if hits else None

    rss = {f"{int(p * 100)}%": at(p) for p in (0.1, 0.25, 0.5, 0.75, 1.0)}
    if rss["100%"] is None and during:
        rss["100%"] = during[-1][1]
    growth = None
    if rss["25%"] is not None and rss["100%"] is not None:
        growth = round((rss["100%"] - rss["25%"]) / (0.75 * total / 1000), 2)
    after = [s[1] for s in samples if s[3]]
    return {
        "store": store,
        "wall_s": round(wall, 1),
        "rss_mib": rss,
        "rss_growth_mib_per_1000_frames_25_to_100": growth,
        "rss_peak_mib": max((s[1] for s in samples), default=None),
        "rss_peak_after_job_mib": max(after, default=None),  # the batch pass (and the report)
        "samples": samples[:: max(1, len(samples) // 200)],
        **info,
    }


def _read(path: Path) -> str:
    try:
        return path.read_text()
    except OSError:
        return ""


def child(folder: str, out: str, store: bool, weights, gallery) -> None:
    """Run the job; print one JSON line: the job's timings and what the store's sink keeps in RAM."""
    import jaxface
    from jaxface import run
    from jaxface.pipeline import FacePipeline
    from jaxface.rundir import STORE_FILE

    jaxface.enable_compilation_cache()

    sinks, whole_pass = [], []
    finalize = run.finalize

    def timed_finalize(*a, **kw):  # the whole pass: names, groups, rewrite, commit, report page
        t0 = time.perf_counter()
        try:
            return finalize(*a, **kw)
        finally:
            whole_pass.append(time.perf_counter() - t0)

    run.finalize = timed_finalize  # the batch pass as the plain run calls it (jaxface.run)
    original = run.attach_store

    def attach(pipe, sink, online=False, swap_back=None):
        s = original(pipe, sink, online=online, swap_back=swap_back)
        sinks.append(s)
        return s

    run.attach_store = attach
    pipe = FacePipeline(gallery, weights)
    t0 = time.perf_counter()
    report = pipe.run([folder], out, force=True, store=store, progress=False)
    wall = time.perf_counter() - t0
    info = report.get("batch") or {}
    job_s = report["elapsed_s"]
    store_s = report.get("store_s") or 0.0
    batch_s = whole_pass[0] if whole_pass else 0.0
    result = {
        "status": report["status"],
        "camera_frames": report["camera_frames"],
        "job_elapsed_s": job_s,
        "first_step_s": report.get("first_step_s"),
        "in_process_wall_s": round(wall, 2),
        "timings_s": report.get("timings_s"),
        "faces_embedded": report.get("faces_embedded"),
        "store_s": store_s,
        "batch_pass_s": round(batch_s, 3),  # finalize as a whole, with the report page
        "batch_pass_own_elapsed_s": info.get("elapsed_s"),
        "store_and_batch_share_of_job": round((store_s + batch_s) / (job_s + batch_s), 4)
        if store
        else None,
        "batch": {
            k: info.get(k)
            for k in ("tracks", "named_tracks", "groups", "recognitions", "early_rows")
        },
        "store_bytes": os.path.getsize(Path(out) / STORE_FILE) if store else None,
    }
    if sinks:  # what the sink keeps in RAM while the job runs (per track: best thumbnail qualities)
        s = sinks[0]
        result["sink_ram"] = {"best_qualities_tracks": len(s._best), "pending": len(s._pending)}
    print(json.dumps(result, default=float))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=2200)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--weights", default=None)
    ap.add_argument(
        "--gallery",
        default=None,
        help="a gallery file (default: one person, Lin-Manuel Miranda from frame 130 of the clip)",
    )
    ap.add_argument(
        "--no-gallery",
        action="store_true",
        help="no gallery: the run with the store embeds every face for grouping, the run without embeds none",
    )
    ap.add_argument("--no-compare", action="store_true", help="only the run with the store")
    ap.add_argument("--out", type=Path, default=RESULTS / "bench_store.json")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--child-store", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--child-no-store", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(*args.child, args.child_store, args.weights, args.gallery)
        return 0
    uptime = lambda: subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()  # noqa: E731
    result = {
        "command": "python -m experiments.bench_store " + " ".join(argv or sys.argv[1:]),
        "frames": args.frames,
        "footage": "fr_short_hamilton_clip.mp4 (640x360) looped, 1 camera",
        "gallery": args.gallery,
        "load_average_before": uptime(),
        "runs": [],
    }
    with tempfile.TemporaryDirectory(prefix="bench_store_") as tmp:
        tmp = Path(tmp)
        folder = build_frames(tmp, args.frames)
        if args.gallery is None and not args.no_gallery:
            args.gallery = str(one_person_gallery(tmp / "gallery.db", folder, args.weights))
            result["gallery"] = "lin_manuel_miranda (1 photo: frame 130 of the clip)"
        # warm the compilation cache first (the first 100 frames), so that no measured run pays for compiling
        short = tmp / "hamilton_warm"
        short.mkdir()
        for p in sorted(folder.iterdir())[:100]:
            (short / p.name).symlink_to(p.resolve())
        warm = run_child(
            short, tmp / "warm", True, argparse.Namespace(**{**vars(args), "frames": 100})
        )
        result["warm_up_wall_s"] = warm["wall_s"]
        for r in range(args.repeats):
            for store in (True,) if args.no_compare else (True, False):
                entry = run_child(folder, tmp / f"run_{r}_{store}", store, args)
                entry["repeat"] = r
                print(
                    json.dumps(
                        {k: entry[k] for k in ("store", "wall_s", "rss_mib", "job_elapsed_s")}
                    ),
                    file=sys.stderr,
                )
                result["runs"].append(entry)
    with_store = [e for e in result["runs"] if e["store"]]
    without = [e for e in result["runs"] if not e["store"]]
    result["median"] = {
        "store_and_batch_share_of_job": float(
            np.median([e["store_and_batch_share_of_job"] for e in with_store])
        ),
        "wall_s_with_store": float(np.median([e["wall_s"] for e in with_store])),
        "wall_s_without_store": float(np.median([e["wall_s"] for e in without]))
        if without
        else None,
        "rss_growth_mib_per_1000_frames_with_store": float(
            np.median([e["rss_growth_mib_per_1000_frames_25_to_100"] for e in with_store])
        ),
    }
    result["load_average_after"] = uptime()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1, default=float))
    print(json.dumps(result["median"], indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
