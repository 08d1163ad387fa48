"""Mixed-resolution job: cameras at their own size (groups) against each camera alone and against the old single
canvas of the largest camera, side by side in one process, plus the identity evaluation's footage at native and 1/3
with the automatic scale.

    python -m experiments.bench_mixed                 # ~15 min on 2 loaded cores; --steps N, --repeats R
    python -m experiments.bench_mixed --identity      # also: identity F at native and 1/3 with default settings
    python -m experiments.bench_mixed --no-speed --native   # native footage: automatic scale vs fixed 1

Cameras (the job's default settings, automatic scale): the 640x360 hamilton clip and a 320x180 copy of it, a
320x240 YouTube Faces clip and that clip at 1/3 (107x80); the copies are made here with INTER_AREA, and the automatic
rule enlarges the small ones.
Every variant runs the same steps on the same arrays with the same compiled programs (a warm-up pass of each variant
compiles first; compile time is reported separately), timed ``--repeats`` times in rotation, medians reported:

* ``grouped``: all cameras in one job (each at its own canvas, one compiled step per canvas bucket);
* ``alone``: each camera in its own job, the sum of their times (and each one's rows, compared with grouped);
* ``one_canvas``: all cameras on one canvas of the largest bucket (what run_job did before groups), emulated by
  replacing ``jaxface.runner.camera_groups`` with one group.

Results: ``experiments/results/bench_mixed.json`` (with ``uptime`` load before and after).
"""

import argparse
import os
import time

import numpy as np

from experiments._bench_common import machine, median, write_results

YTF = ["Aaron_Guiel", "Agbani_Darego", "Aishwarya_Rai", "Albert_Brooks"]


def _frames(path, count):
    from jaxface.video import open_source

    return np.stack([f for _, f, _ in open_source(str(path), "x").frames(0, count)])


def cameras(steps: int) -> dict:
    import cv2

    from jaxface._shared import shared_path

    ytf_root = shared_path("data", "youtube_faces", "Aaron_Guiel")
    clip = next(p for p in sorted(ytf_root.iterdir()) if p.is_dir())
    ytf = _frames(clip, steps)
    ham = _frames(shared_path("data", "videos", "fr_short_hamilton_clip.mp4"), steps)
    return {
        "hamilton_360p": ham,
        "hamilton_half_180p": np.stack(
            [cv2.resize(f, (320, 180), interpolation=cv2.INTER_AREA) for f in ham]
        ),
        "ytf_240p": ytf,
        "ytf_third_80p": np.stack(
            [cv2.resize(f, (107, 80), interpolation=cv2.INTER_AREA) for f in ytf]
        ),
    }


def run(pipe, cams: dict, names: list[str], max_frames=None):
    from jaxface.job.loop import run_job
    from jaxface.job.sinks import MemorySink

    sink = MemorySink()
    t0 = time.perf_counter()
    report = run_job(
        pipe, [cams[n] for n in names], sink, names=names, fps=25.0, progress=False,
        max_frames=max_frames,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    assert report["status"] == "complete", report
    rows = {
        n: [(r.frame, r.track_id, r.box_xyxy, r.score, r.identity) for r in sink.rows[k]]
        for k, n in enumerate(names)
    }
    return wall, rows, report


class one_canvas:
    """Context: run_job puts every camera on one canvas of the largest bucket (the behaviour before groups)."""

    def __enter__(self):
        from jaxface.job import cameras as runner

        self.original = runner.camera_groups

        def single(proc_hw):
            buckets = [runner.canvas_bucket(hw) for hw in proc_hw]
            canvas = (max(h for h, _ in buckets), max(w for _, w in buckets))
            return [(canvas, list(range(len(proc_hw))))]

        runner.camera_groups = single

    def __exit__(self, *exc):
        from jaxface.job import cameras as runner

        runner.camera_groups = self.original


def bench_speed(pipe, steps: int, repeats: int) -> dict:
    cams = cameras(steps)
    names = list(cams)
    variants = {
        "grouped": lambda mf=None: run(pipe, cams, names, mf),
        "alone": lambda mf=None: [run(pipe, cams, [n], mf) for n in names],
        "one_canvas": None,
    }

    def one(mf=None):
        with one_canvas():
            return run(pipe, cams, names, mf)

    variants["one_canvas"] = one
    compile_s = {}
    for key, fn in variants.items():  # compile every program once (and the probes)
        t0 = time.perf_counter()
        fn(3)
        compile_s[key] = round(time.perf_counter() - t0, 2)
    times = {k: [] for k in variants}
    alone_each = {n: [] for n in names}
    result_rows = {}
    for _ in range(repeats):
        for key, fn in variants.items():
            out = fn()
            if key == "alone":
                for n, (wall, rows, _) in zip(names, out):
                    alone_each[n].append(wall)
                    result_rows.setdefault("alone", {}).update(rows)
                times[key].append(sum(w for w, _, _ in out))
            else:
                wall, rows, report = out
                times[key].append(wall)
                result_rows[key] = rows
    processing = {
        n: {k: v for k, v in d.items() if k in ("scale", "processed_size", "canvas")}
        for n, d in pipe_processing(pipe, cams, names).items()
    }
    identical = {n: result_rows["grouped"][n] == result_rows["alone"][n] for n in names}
    one_canvas_identical = {
        n: result_rows["one_canvas"][n] == result_rows["alone"][n] for n in names
    }
    med = {k: round(median(v), 2) for k, v in times.items()}
    return {
        "steps": steps,
        "repeats": repeats,
        "cameras": processing,
        "wall_s_median": med,
        "wall_s_all": {k: [round(x, 2) for x in v] for k, v in times.items()},
        "alone_s_median_each": {n: round(median(v), 2) for n, v in alone_each.items()},
        "grouped_over_sum_alone": round(med["grouped"] / med["alone"], 3),
        "grouped_over_one_canvas": round(med["grouped"] / med["one_canvas"], 3),
        "first_pass_s_with_compile": compile_s,
        "rows_identical_to_alone": identical,
        "one_canvas_rows_identical_to_alone": one_canvas_identical,
        "rows_per_camera": {n: len(r) for n, r in result_rows["grouped"].items()},
    }


def bench_native(weights, repeats: int) -> dict:
    """Native footage (the whole 640x360 hamilton clip): the default (automatic scale, which picks 1 there) against
    a fixed ``scale=1``, in rotation after a compiling pass; the difference is the probe."""
    from experiments._bench_common import hamilton_frames
    from jaxface.job.config import PipelineConfig
    from jaxface.pipeline import FacePipeline

    cams = {"hamilton": np.stack(hamilton_frames())}
    pipes = {
        "auto": FacePipeline(None, weights),
        "fixed_1": FacePipeline(None, weights, config=PipelineConfig(scale=1.0)),
    }
    for pipe in pipes.values():
        run(pipe, cams, ["hamilton"], 3)
    times = {k: [] for k in pipes}
    rows = {}
    for _ in range(repeats):
        for key, pipe in pipes.items():
            wall, rows[key], _ = run(pipe, cams, ["hamilton"])
            times[key].append(wall)
    med = {k: round(median(v), 2) for k, v in times.items()}
    return {
        "frames": len(cams["hamilton"]),
        "wall_s_median": med,
        "wall_s_all": {k: [round(x, 2) for x in v] for k, v in times.items()},
        "auto_over_fixed": round(med["auto"] / med["fixed_1"], 3),
        "rows_identical": rows["auto"] == rows["fixed_1"],
    }


def pipe_processing(pipe, cams, names) -> dict:
    from jaxface.job.cameras import camera_scales, processed_hw
    from jaxface.video import open_source

    sources = [open_source(cams[n], n) for n in names]
    scales, notes = camera_scales(pipe, sources)
    for s, sc in zip(sources, scales):
        h, w = processed_hw(s.info.height, s.info.width, sc)
        notes["cameras"][s.info.name]["processed_size"] = [w, h]
    return notes["cameras"]


def bench_identity(weights, conditions=None) -> dict:
    """Identity F of the tracking mode on the identity evaluation's footage, its protocol and gallery, with the
    job's default settings: native frames, and frames that arrive at 1/3 (INTER_AREA, 107x80) so that the automatic
    scale decides; plus the fixed ``scale=1`` run at native (the rule must give the same) for speed."""
    from experiments.identity_eval import protocol, scoring
    from experiments.identity_eval.__main__ import PROTOCOL_THRESHOLD, open_gallery
    from experiments.identity_eval.data import load_clips
    from jaxface.job.config import PipelineConfig

    models = protocol.Models(weights)
    clips = load_clips()
    cams = [c.eval_frames(None) for c in clips]
    gallery, _ = open_gallery(clips, models, distractors=True, fresh=False, log=print)
    labels = [(c.eval_boxes(len(cam)), c.person) for c, cam in zip(clips, cams)]
    out = {}
    small, back = protocol.downscale_cameras(cams, 1 / 3)
    wanted = conditions
    all_conditions = {
        "native_auto": (cams, None, None),
        "native_fixed_1": (cams, None, 1.0),
        "third_auto": (small, back, None),
        "third_fixed_1": (small, back, 1.0),
    }
    for key, (frames, b, scale) in all_conditions.items():
        if wanted and key not in wanted:
            continue
        cfg = PipelineConfig(threshold=PROTOCOL_THRESHOLD, scale=scale)
        predictions, rep = track(models.pipeline(gallery, cfg), frames, b)
        total = scoring.score_all(labels, predictions)["total"].to_json()
        out[key] = {
            **{k: total[k] for k in ("precision", "recall", "f") if k in total},
            "counts": total,
            "steady_camera_frames_per_s": rep.get("steady_camera_frames_per_s"),
            "elapsed_s": rep.get("elapsed_s"),
            "scales": rep["processing"],
        }
        print(key, out[key]["f"] if "f" in out[key] else total, flush=True)
    return out


def track(pipe, cameras, back):
    """experiments.identity_eval.protocol.run_tracking's predictions (boxes in label pixels), for any scale setting
    (its warm-up needs a numeric scale): the job on the cameras as arrays, as FacePipeline.process runs it."""
    from experiments.identity_eval.scoring import Prediction
    from jaxface.job.loop import run_job
    from jaxface.job.sinks import MemorySink

    back = back or [np.ones(4, np.float32)] * len(cameras)
    sink = MemorySink()
    names = [f"camera{i}" for i in range(len(cameras))]
    report = run_job(pipe, cameras, sink, names=names, fps=25.0, progress=False)
    assert report["status"] == "complete", (report, sink.errors)
    predictions = []
    for c, cam in enumerate(cameras):
        frames = [[] for _ in range(len(cam))]
        for r in sink.rows[c]:
            box = tuple(float(v) for v in np.asarray(r.box_xyxy, np.float32) * back[c])
            frames[r.frame - 1].append(Prediction(box, r.identity))
        predictions.append(frames)
    report["processing"] = {n: d["scale"] for n, d in sink.meta["processing"]["cameras"].items()}
    return predictions, report


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--weights", default=None)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--identity", action="store_true", help="also the identity evaluation's F")
    p.add_argument("--no-speed", action="store_true")
    p.add_argument(
        "--native", action="store_true", help="also native speed: automatic vs fixed scale 1"
    )
    p.add_argument(
        "--conditions",
        nargs="*",
        default=None,
        help="identity conditions (default all): native_auto native_fixed_1 third_auto third_fixed_1",
    )
    p.add_argument("--out", default="bench_mixed")
    args = p.parse_args(argv)
    from jaxface.pipeline import FacePipeline

    result = {"machine": machine(), "load_before": os.getloadavg()}
    if not args.no_speed:
        pipe = FacePipeline(None, args.weights)
        result["speed"] = bench_speed(pipe, args.steps, args.repeats)
        print(result["speed"], flush=True)
    if args.native:
        result["native"] = bench_native(args.weights, args.repeats)
        print(result["native"], flush=True)
    if args.identity:
        result["identity"] = bench_identity(args.weights, args.conditions)
    result["load_after"] = os.getloadavg()
    print("wrote", write_results(args.out, result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
