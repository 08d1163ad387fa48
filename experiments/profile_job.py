"""Where the whole job's time goes, piece by piece (issue 13 item 1): the job as `jaxface track` runs it, in-process,
with timers around each piece the runner calls and a cProfile of the host side.

    python experiments/profile_job.py --cameras 4 --max-frames 120
    JAX_NUM_CPU_DEVICES=2 python experiments/profile_job.py --cameras 4     # the camera axis over 2 host devices

Pieces (wall seconds summed over the run, and per camera-frame): the compiled detect + SORT step (dispatch and wait,
which the runner times as ``detect_track_s`` together with the next step's decode), the recogniser's embedding call,
the rest of ``recognise`` (choosing faces, matching, the store hook), ``rows_for_step``, the sinks' ``write``
(CSV rows, store thumbnails), the checkpoints and the decode threads' work (measured in the decoding threads).
Every camera is a copy of the hamilton clip; the gallery is `jaxface enroll ../shared/data/identities`.
"""

import argparse
import cProfile
import io
import json
import os
import pstats
import shutil
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench_common import machine, write_results  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--gallery", default=None)
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--detect-every", type=int, default=1)
    ap.add_argument(
        "--no-profile", action="store_true", help="timers only (cProfile adds overhead)"
    )
    ap.add_argument("--out", default=None, help="results name under experiments/results/")
    args = ap.parse_args(argv)

    import jax

    from jaxface import enable_compilation_cache
    from jaxface import video as video_mod
    from jaxface._shared import shared_path
    from jaxface.job.config import PipelineConfig
    from jaxface.pipeline import FacePipeline

    enable_compilation_cache()
    work = Path(tempfile.mkdtemp(prefix="profile_job_"))
    clip = shared_path("data", "videos", "fr_short_hamilton_clip.mp4")
    cams = []
    for c in range(args.cameras):
        (work / f"cam{c}").mkdir()
        cams.append(str(shutil.copyfile(clip, work / f"cam{c}" / clip.name)))
    gallery = args.gallery
    if gallery is None:
        gallery = str(work / "people.db")
        ident = shared_path("data", "identities")
        subprocess.run(
            [sys.executable, "-m", "jaxface", "enroll", str(ident), "--gallery", gallery],
            check=True,
            capture_output=True,
        )
    pipe = FacePipeline(
        gallery, args.weights, config=PipelineConfig(detect_every=args.detect_every)
    )
    spent = defaultdict(float)
    calls = defaultdict(int)

    def timed(obj, name, key):
        inner = getattr(obj, name)

        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return inner(*a, **k)
            finally:
                spent[key] += time.perf_counter() - t0
                calls[key] += 1

        setattr(obj, name, wrapper)

    for name, key in (
        ("_detect_track", "detect_track dispatch"),
        ("_predict_track", "predict_track dispatch"),
        ("_embed_gathered", "embed (network call)"),
        ("recognise", "recognise (all)"),
        ("rows_for_step", "rows_for_step"),
    ):
        timed(pipe, name, key)
    # decode: the readers' threads, measured in the thread (overlaps the main thread)
    real_frames = video_mod.VideoSource.frames

    def frames(self, start=0, stop=None):
        it = real_frames(self, start, stop)
        while True:
            t0 = time.perf_counter()
            try:
                item = next(it)
            except StopIteration:
                return
            finally:
                spent["decode (reader threads)"] += time.perf_counter() - t0
            yield item

    video_mod.VideoSource.frames = frames
    from jaxface.job import sinks as runner_mod

    for cls, name, key in (
        (runner_mod.DirectorySink, "write", "sink write (CSV)"),
        (runner_mod.DirectorySink, "checkpoint", "checkpoints"),
    ):
        inner = getattr(cls, name)

        def wrapper(self, *a, _inner=inner, _key=key, **k):
            t0 = time.perf_counter()
            try:
                return _inner(self, *a, **k)
            finally:
                spent[_key] += time.perf_counter() - t0

        setattr(cls, name, wrapper)
    # a first short run compiles everything (and fills the cache), so the profile is the warm job
    pipe.run(cams, work / "warm", progress=False, max_frames=3)
    spent.clear()
    calls.clear()
    prof = None if args.no_profile else cProfile.Profile()
    t0 = time.perf_counter()
    if prof is not None:
        prof.enable()
    report = pipe.run(cams, work / "out", progress=False, max_frames=args.max_frames)
    if prof is not None:
        prof.disable()
    wall = time.perf_counter() - t0
    frames_done = report.get("camera_frames") or 1
    spent["recognise (host part)"] = spent["recognise (all)"] - spent["embed (network call)"]
    pieces = {
        k: {"s": round(v, 3), "ms_per_camera_frame": round(1000 * v / frames_done, 3)}
        for k, v in sorted(spent.items(), key=lambda kv: -kv[1])
    }
    print(
        f"{args.cameras} cameras, {frames_done} camera-frames, wall {wall:.2f} s, "
        f"devices {len(jax.local_devices())}, load {os.getloadavg()[0]:.2f}"
    )
    for k, v in pieces.items():
        print(f"  {k:<28} {v['s']:8.3f} s  {v['ms_per_camera_frame']:7.3f} ms/camera-frame")
    print("  job timings_s:", json.dumps(report.get("timings_s")))
    top = ""
    if prof is not None:
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(25)
        top = buf.getvalue()
        print(top)
    if args.out:
        payload = {
            "machine": machine(),
            "command": " ".join(sys.argv),
            "host_devices": len(jax.local_devices()),
            "wall_s": round(wall, 3),
            "camera_frames": frames_done,
            "pieces": pieces,
            "job_timings_s": report.get("timings_s"),
            "cprofile_top_tottime": top.splitlines()[:60],
        }
        print(f"wrote {write_results(args.out, payload)}")
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
