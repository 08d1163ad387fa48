"""The two networks in Flax/XLA:CPU and in onnxruntime (jaxface.ort_backend), side by side in one process.

    python -m experiments.bench_onnx [--weights DIR] [--rounds 15] [--threads N]
        [--what detector step recognizer] [--out experiments/results/bench_onnx.json]

Tables (every variant of a table is built first, then all are called in round-robin order for ``--rounds`` rounds,
so machine load hits them alike; per variant: median and minimum wall time, median process CPU time (all cores
together), per frame or per face, the ratio to the first variant and the largest output difference to it):

  detector    RetinaFace network only on 640x360 hamilton frames at batch 1 and 4: the jitted Flax network as
              detect_faces runs it (border masking on), OrtDetector with the cores given and with 1 thread, and
              the exported graph with in-graph masking (retinaface_graph(border_exact=True)).
  step        the whole detection step: jitted detect_faces vs ORT heads + the jitted detections_from_heads
              (the same decoding/top-k/NMS code), batch 1 and 4, the job's post-processing settings.
  recognizer  MobileFaceNet (foamliu) on aligned crops at batch 1, 32 and 128: the Recognizer's jitted
              embed_aligned (chunk 4, the default) vs OrtRecognizer.embed (the cores given, 1 thread).
  job         (only with --what job) ``jaxface track`` on 4 copies of the hamilton clip, whole process, warm
              compilation cache, --backend jax and onnxruntime alternating (--job-repeats), CSVs compared.

Compile time (first call of the jitted function) and session creation (graph build + InferenceSession) are timed
separately and never enter the tables. The 1-minute load average is recorded before and after each table.
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from experiments._common import alternate, hamilton_frames, machine, median, write_results


def _diff(a, b) -> float:
    import jax

    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return max(
        (
            float(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)).max())
            for x, y in zip(la, lb)
        ),
        default=0.0,
    )


def _table(title: str, fns: dict, setup_s: dict, rounds: int, per: int, unit: str) -> dict:
    import jax

    outputs = {k: jax.device_get(f()) for k, f in fns.items()}  # warm-up (and the outputs compared)
    first = next(iter(fns))
    load0 = os.getloadavg()[0]
    t = alternate(fns, rounds)
    load1 = os.getloadavg()[0]
    base = median(t["wall"][first])
    rows = []
    for k in fns:
        wall, cpu = median(t["wall"][k]), median(t["cpu"][k])
        rows.append(
            {
                "variant": k,
                f"median_wall_ms_per_{unit}": 1e3 * wall / per,
                f"min_wall_ms_per_{unit}": 1e3 * min(t["wall"][k]) / per,
                f"median_cpu_ms_per_{unit}": 1e3 * cpu / per,
                f"{unit}s_per_s_median": per / wall,
                "speedup_vs_first_median_wall": base / wall,
                "setup_s": setup_s.get(k),
                "max_abs_diff_vs_first": _diff(outputs[k], outputs[first]),
            }
        )
    print(f"\n{title}  (load {load0:.1f} -> {load1:.1f}, {rounds} rounds)")
    print(
        f"  {'variant':34s} {'med ms/' + unit:>12s} {'min ms/' + unit:>12s} {'cpu ms/' + unit:>12s} "
        f"{unit + 's/s':>9s} {'x':>6s} {'setup s':>8s} {'max diff':>9s}"
    )
    for r in rows:
        print(
            f"  {r['variant']:34s} {r[f'median_wall_ms_per_{unit}']:12.2f} {r[f'min_wall_ms_per_{unit}']:12.2f} "
            f"{r[f'median_cpu_ms_per_{unit}']:12.2f} {r[f'{unit}s_per_s_median']:9.1f} "
            f"{r['speedup_vs_first_median_wall']:6.2f} {r['setup_s'] or 0:8.2f} {r['max_abs_diff_vs_first']:9.2g}"
        )
    return {
        "title": title,
        "load_before": load0,
        "load_after": load1,
        "rounds": rounds,
        "rows": rows,
    }


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def _frames(batch: int) -> np.ndarray:
    frames = hamilton_frames(100)
    if not frames:
        return np.random.default_rng(0).integers(0, 256, (batch, 360, 640, 3), np.uint8)
    return np.stack([frames[(25 * i) % len(frames)] for i in range(batch)])


def detector_table(det, rounds, threads, batch) -> dict:
    import jax
    import jax.numpy as jnp

    from jaxface.models.retinaface import RetinaFace
    from jaxface.onnx_export import retinaface_graph
    from jaxface.ort_backend import OrtDetector, make_session

    frames = _frames(batch)
    hw = np.tile(np.asarray(frames.shape[1:3], np.int32), (batch, 1))
    cfg = det.model_config

    @jax.jit
    def flax_net(p, f, s):
        x = f.astype(jnp.float32) - jnp.asarray(cfg.mean_bgr, jnp.float32)
        return RetinaFace(cfg).apply({"params": p}, x, valid_hw=s)[0]

    fd, sd = jnp.asarray(frames), jnp.asarray(hw)
    _, compile_s = _timed(lambda: jax.block_until_ready(flax_net(det.params, fd, sd)))
    ort, session_s = _timed(lambda: OrtDetector.from_detector(det, threads=threads))
    ort1, session1_s = _timed(lambda: OrtDetector.from_detector(det, threads=1))
    host = jax.tree_util.tree_map(np.asarray, det.params)
    masked, masked_s = _timed(
        lambda: make_session(retinaface_graph(host, cfg, border_exact=True), threads)
    )

    def as_dict(o):
        return {"loc": o[0], "conf": o[1], "landms": o[2]}

    fns = {
        "flax (XLA:CPU, masked)": lambda: flax_net(det.params, fd, sd),
        f"onnxruntime {threads} threads": lambda: as_dict(ort.heads(frames, hw)),
        "onnxruntime 1 thread": lambda: as_dict(ort1.heads(frames, hw)),
        "onnxruntime graph-masked": lambda: as_dict(
            masked.run(None, {"frames": frames, "image_hw": hw})
        ),
    }
    table = _table(
        f"detector network, 640x360, batch {batch}",
        fns,
        {
            "flax (XLA:CPU, masked)": compile_s,
            f"onnxruntime {threads} threads": session_s,
            "onnxruntime 1 thread": session1_s,
            "onnxruntime graph-masked": masked_s,
        },
        rounds,
        batch,
        "frame",
    )
    return table


def step_table(det, rounds, threads, batch) -> dict:
    import jax
    import jax.numpy as jnp

    from jaxface.detector import DetectorConfig, detect_faces, detections_from_heads
    from jaxface.ort_backend import OrtDetector

    frames = _frames(batch)
    hw = np.tile(np.asarray(frames.shape[1:3], np.int32), (batch, 1))
    cfg, dc = det.model_config, DetectorConfig(min_score=0.5, max_faces=32, pre_nms_topk=256)
    kw = dict(model_config=cfg, pre_nms_topk=dc.pre_nms_topk, max_faces=dc.max_faces)
    post = jax.jit(
        detections_from_heads,
        static_argnames=("canvas_hw", "model_config", "pre_nms_topk", "max_faces"),
    )
    ms, iou = jnp.float32(dc.min_score), jnp.float32(dc.nms_iou)
    fd, sd = jnp.asarray(frames), jnp.asarray(hw)
    _, compile_s = _timed(
        lambda: jax.block_until_ready(detect_faces(det.params, fd, sd, ms, iou, **kw))
    )
    ort, session_s = _timed(lambda: OrtDetector.from_detector(det, threads=threads))

    def ort_step():
        heads = ort.heads(frames, hw)
        return post(*heads, sd, ms, iou, canvas_hw=frames.shape[1:3], **kw)

    _, post_compile_s = _timed(lambda: jax.block_until_ready(ort_step()))
    table = _table(
        f"detection step (network + decoding + top-k + NMS), 640x360, batch {batch}",
        {
            "jax detect_faces": lambda: detect_faces(det.params, fd, sd, ms, iou, **kw),
            "onnxruntime + jax post": ort_step,
        },
        {"jax detect_faces": compile_s, "onnxruntime + jax post": session_s + post_compile_s},
        rounds,
        batch,
        "frame",
    )
    return table


def recognizer_table(rec, rounds, threads, batch) -> dict:
    import jax.numpy as jnp

    from jaxface._shared import shared_path
    from jaxface.ort_backend import OrtRecognizer

    fixture = shared_path("fixtures", "mobilefacenet_foamliu.npz")
    if fixture is not None:
        base = np.load(fixture)["crops_bgr"].astype(np.float32)
    else:
        base = np.random.default_rng(0).integers(0, 256, (33, 112, 112, 3)).astype(np.float32)
    crops = base[np.arange(batch) % len(base)]
    cd = jnp.asarray(crops)
    _, compile_s = _timed(lambda: np.asarray(rec._embed_aligned(rec.params, cd)))
    ort, session_s = _timed(lambda: OrtRecognizer.from_recognizer(rec, threads=threads))
    ort1, session1_s = _timed(lambda: OrtRecognizer.from_recognizer(rec, threads=1))
    return _table(
        f"MobileFaceNet ({rec.config.name}), batch {batch}",
        {
            "flax (XLA:CPU, chunk 4)": lambda: rec._embed_aligned(rec.params, cd),
            f"onnxruntime {threads} threads": lambda: ort.embed(crops),
            "onnxruntime 1 thread": lambda: ort1.embed(crops),
        },
        {
            "flax (XLA:CPU, chunk 4)": compile_s,
            f"onnxruntime {threads} threads": session_s,
            "onnxruntime 1 thread": session1_s,
        },
        rounds,
        batch,
        "face",
    )


def job_table(
    weights, repeats: int, cameras: int, max_frames: int | None = None, gallery_from=None
) -> dict:
    """``jaxface track`` (whole process, warm compilation cache) on ``cameras`` copies of the hamilton clip with the
    12-person gallery of ../shared/data/identities, --backend jax and onnxruntime alternating; one warm-up run of
    each first. Reports wall seconds per run and the summary.json timings, and checks the CSVs are identical."""
    import shutil
    import subprocess
    import tempfile

    from jaxface._shared import shared_path

    clip = shared_path("data", "videos", "fr_short_hamilton_clip.mp4")
    people = shared_path("data", "identities")
    if clip is None or people is None:
        print(
            "job table skipped: the hamilton clip or identities/ is not in ../shared",
            file=sys.stderr,
        )
        return {"title": "job", "skipped": True}
    tmp = Path(tempfile.mkdtemp(prefix="bench_onnx_job_"))
    py = [sys.executable, "-m", "jaxface"]
    w = ["--weights", str(weights)] if weights else []
    env = {**os.environ, "JAXFACE_CACHE": str(tmp / "cache")}
    try:
        inputs = []
        for c in range(cameras):  # the job refuses one input given twice: copies
            (tmp / f"cam{c}").mkdir()
            inputs.append(str(shutil.copy(clip, tmp / f"cam{c}" / "hamilton.mp4")))
        gallery = tmp / "people.db"
        if gallery_from is not None:  # a copy: keep the original untouched
            shutil.copy(gallery_from, gallery)
        else:
            subprocess.run(
                [*py, "enroll", str(people), "--gallery", str(gallery), *w],
                check=True,
                capture_output=True,
                env=env,
            )
        runs = {"jax": [], "onnxruntime": []}
        timings = {"jax": [], "onnxruntime": []}
        csvs = {}
        for r in range(repeats + 1):
            for backend in runs:
                out = tmp / f"out_{backend}_{r}"
                cmd = [*py, "track", *inputs, "--gallery", str(gallery), "--out", str(out)]
                cmd += [*w, "--quiet", "--backend", backend]
                if max_frames is not None:
                    cmd += ["--max-frames", str(max_frames)]
                t0 = time.perf_counter()
                subprocess.run(cmd, check=True, capture_output=True, env=env)
                wall = time.perf_counter() - t0
                summary = json.loads((out / "summary.json").read_text())
                if r == 0:
                    csvs[backend] = {p.name: p.read_bytes() for p in sorted(out.glob("*.csv"))}
                    continue  # warm-up: fills the compilation cache
                runs[backend].append(wall)
                timings[backend].append(summary.get("run", {}).get("timings"))
        a = [line for n in sorted(csvs["jax"]) for line in csvs["jax"][n].decode().splitlines()]
        b = [
            line
            for n in sorted(csvs["onnxruntime"])
            for line in csvs["onnxruntime"][n].decode().splitlines()
        ]
        same = {
            "rows": [len(a), len(b)],
            "rows_differing": sum(x != y for x, y in zip(a, b)) + abs(len(a) - len(b)),
            "rows_with_other_track_or_name": sum(
                x.split(",")[:2] + x.split(",")[10:11] != y.split(",")[:2] + y.split(",")[10:11]
                for x, y in zip(a, b)
            ),
        }
        rows = [
            {
                "backend": b,
                "wall_s": runs[b],
                "median_wall_s": median(runs[b]),
                "camera_frames": min(275, max_frames or 275) * cameras,
                "timings": timings[b],
            }
            for b in runs
        ]
        steps = max_frames or 275
        print(
            f"\njaxface track, {cameras} x hamilton ({steps} steps), warm cache, {repeats} repeats"
        )
        for row in rows:
            print(
                f"  {row['backend']:12s} median {row['median_wall_s']:.1f} s  runs {row['wall_s']}"
            )
        print(f"  CSVs of the two backends: {same}")
        return {
            "title": "job",
            "rows": rows,
            "csv_comparison": same,
            "load_after": os.getloadavg()[0],
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--weights", type=Path, default=None)
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument(
        "--threads", type=int, default=None, help="ORT intra-op threads (default: the cores given)"
    )
    ap.add_argument(
        "--what",
        nargs="+",
        default=["detector", "step", "recognizer"],
        help="tables: detector step recognizer (default) and job (jaxface track, minutes)",
    )
    ap.add_argument("--job-repeats", type=int, default=2)
    ap.add_argument("--job-cameras", type=int, default=4)
    ap.add_argument(
        "--job-gallery", type=Path, default=None, help="use a copy of this gallery (default: enrol)"
    )
    ap.add_argument(
        "--job-max-frames", type=int, default=None, help="steps per job run (default: all)"
    )
    ap.add_argument("--det-batches", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--rec-batches", type=int, nargs="+", default=[1, 32, 128])
    ap.add_argument("--out", default="bench_onnx", help="name of the JSON in experiments/results/")
    args = ap.parse_args()

    import jax

    from jaxface.detector import FaceDetector
    from jaxface.ort_backend import default_threads
    from jaxface.recognizer import Recognizer

    threads = args.threads or default_threads()
    payload = {"machine": machine(), "ort_threads": threads, "rounds": args.rounds, "tables": []}
    try:
        import onnxruntime

        payload["machine"]["onnxruntime"] = onnxruntime.__version__
    except ImportError:
        print("onnxruntime is not installed: pip install 'jaxface[onnx]'", file=sys.stderr)
        return 2
    print(
        f"jax {jax.__version__}, onnxruntime {onnxruntime.__version__}, ORT threads {threads}, load {os.getloadavg()}"
    )
    if "detector" in args.what or "step" in args.what:
        det = FaceDetector(args.weights)
        for b in args.det_batches:
            if "detector" in args.what:
                payload["tables"].append(detector_table(det, args.rounds, threads, b))
            if "step" in args.what:
                payload["tables"].append(step_table(det, args.rounds, threads, b))
    if "recognizer" in args.what:
        rec = Recognizer(args.weights)
        for b in args.rec_batches:
            payload["tables"].append(recognizer_table(rec, args.rounds, threads, b))
    if "job" in args.what:
        payload["tables"].append(
            job_table(
                args.weights,
                args.job_repeats,
                args.job_cameras,
                args.job_max_frames,
                args.job_gallery,
            )
        )
    path = write_results(args.out, payload)
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
