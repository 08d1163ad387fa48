"""The whole job as users run it (`jaxface track`, whole process, wall time), against the upstream torch job.

    python -m experiments.bench_job                                 # 1, 4, 8 cameras; --detect-every 1 and 2
    python -m experiments.bench_job --cameras 4 --detect-every 1 2 3 --devices 1 2 --repeats 3

Every camera is a copy of the 640x360 hamilton clip (275 frames; copies in a temporary folder, because an input given
twice is refused), the gallery is `jaxface enroll ../shared/data/identities` (12 people), the settings are the
defaults (recognition every 5th frame, batch pass) apart from the ones varied. The compilation cache is a folder of
this run, warmed by one untimed run of every variant first, so the timed runs are "cache warm". Variants run
interleaved (round-robin) for ``--repeats`` rounds and the medians are reported, with the `summary.json` timings
(detect + SORT, embedding, first step) of the median run. ``--devices`` runs the job with ``JAX_NUM_CPU_DEVICES``
host devices (the camera axis sharded over them, jaxface.camera_sharding).

The upstream figure: the upstream torch pipeline took 47.7 s for 4 cameras of this clip on this machine kind (one
camera after another, ~11.9 s per camera; issue 13's measurement), so its time for C cameras is taken as 11.9 s x C.
(Issue 23 timed it again on its machine of this kind at 103.1-108.6 s for the same 4 cameras; machines of one kind
differ, so compare trees side by side with ``--trees`` rather than with either figure.)

``--mixed`` runs, instead, three cameras of three sizes (the clip's first 100 frames resized to 1920x1080, 640x360
and 320x240, made here) together and each alone, interleaved: a run of several canvas groups should cost no more
than its cameras' own runs minus the starts it saves (``mixed_vs_separate``).

``--parts`` measures, in this process on the job's own devices, what the job's parts cost at the networks' own
speed over the same frames: the detector network alone and the job's detect + SORT step (sharded over the host
devices as the job does) for every step of C cameras, and the recogniser on batches of ``EMBED_BATCH`` aligned faces
(as many faces as the median job embedded); ``parts`` in the results compares them with the job's ``elapsed_s``.

Each row also splits the wall time: ``start_s`` (the whole process minus the job's ``elapsed_s``: imports, weights,
probe, programs, the batch pass), ``detect_track_s``, ``embed_s`` and ``store_s`` of the median run.
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

from experiments._common import machine, write_results

UPSTREAM_S_PER_CAMERA = 11.9  # 47.7 s / 4 cameras (issue 13)
UPSTREAM_4_CAMERAS_S = 47.7
CLIP_FRAMES = 275  # the hamilton clip


def _shared(*parts):
    from jaxface._shared import shared_path

    path = shared_path(*parts)
    if path is None:
        sys.exit(f"bench_job: {'/'.join(parts)} not found in the shared folder (JAXFACE_SHARED)")
    return path


def _run(cmd, env, cwd=None) -> tuple[float, int, str]:
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=cwd)
    return time.perf_counter() - t0, out.returncode, out.stderr[-2000:]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None, help="converted weights (default: $JAXFACE_WEIGHTS)")
    ap.add_argument(
        "--gallery", default=None, help="gallery file (default: enrol identities/ once)"
    )
    ap.add_argument("--cameras", type=int, nargs="+", default=[1, 4, 8])
    ap.add_argument("--detect-every", type=int, nargs="+", default=[1, 2])
    ap.add_argument(
        "--devices",
        nargs="+",
        default=["auto"],
        help="host devices per variant: auto (the command's own --cpu-devices default, JAX_NUM_CPU_DEVICES "
        "unset) or a count (JAX_NUM_CPU_DEVICES=N)",
    )
    ap.add_argument(
        "--trees",
        nargs="+",
        default=None,
        help="source trees to compare side by side (each run as `python -m jaxface` with that tree first on "
        "sys.path; e.g. a `git worktree` of an earlier commit); default: the installed jaxface",
    )
    ap.add_argument(
        "--backends",
        nargs="+",
        default=[None],
        help="network backends per variant (`--backend` of the command: jax, onnxruntime); default: the "
        "command's own default",
    )
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--extra", default="", help="more `jaxface track` options for every variant")
    ap.add_argument("--out", default="bench_job", help="results name under experiments/results/")
    ap.add_argument("--cache", default=None, help="compilation cache folder (default: a new one)")
    ap.add_argument(
        "--no-warm", action="store_true", help="no untimed warm-up runs (the cache is warm already)"
    )
    ap.add_argument(
        "--parts",
        action="store_true",
        help="also time the networks alone on the job's devices (the first --cameras value, the installed tree)",
    )
    ap.add_argument(
        "--mixed",
        action="store_true",
        help="three cameras of three sizes together and each alone (instead of --cameras)",
    )
    args = ap.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="bench_job_"))
    cache = args.cache or str(work / "cache")
    env = {**os.environ, "JAXFACE_CACHE": cache, "JAX_PLATFORMS": "cpu"}
    if args.weights:
        env["JAXFACE_WEIGHTS"] = str(Path(args.weights).resolve())
    clip = _shared("data", "videos", "fr_short_hamilton_clip.mp4")
    gallery = args.gallery
    if gallery is None:
        gallery = str(work / "people.db")
        subprocess.run(
            ["jaxface", "enroll", str(_shared("data", "identities")), "--gallery", gallery],
            env=env,
            check=True,
            capture_output=True,
        )
    cams = []
    if args.mixed:
        cams = _mixed_cameras(clip, work / "mixed")
        # the variants' "cameras": 0 = all three together, 1..3 = one of them alone
        args.cameras = [0, 1, 2, 3]
    else:
        for c in range(max(args.cameras)):
            d = work / "cams" / f"cam{c}"
            d.mkdir(parents=True)
            shutil.copyfile(clip, d / clip.name)
            cams.append(str(d / clip.name))

    def inputs(n):
        if args.mixed:
            return cams if n == 0 else [cams[n - 1]]
        return cams[:n]

    trees = [str(Path(t).resolve()) for t in args.trees] if args.trees else [None]
    variants = [
        (n, k, dev, tree, backend)
        for n in args.cameras
        for k in args.detect_every
        for dev in args.devices
        for tree in trees
        for backend in args.backends
    ]

    def command(n, k, out_dir, tree, backend):
        head = ["jaxface"] if tree is None else [sys.executable, "-m", "jaxface"]
        cmd = [*head, "track", *inputs(n), "--gallery", gallery, "--out", str(out_dir)]
        cmd += ["--force", "--quiet", "--detect-every", str(k)]
        if args.max_frames:
            cmd += ["--max-frames", str(args.max_frames)]
        if backend:
            cmd += ["--backend", backend]
        return cmd + args.extra.split()

    def run_variant(n, k, dev, tree, backend, tag):
        out_dir = work / f"out_{n}_{k}_{dev}_{trees.index(tree)}_{backend}_{tag}"
        run_env = {k_: v for k_, v in env.items() if k_ != "JAX_NUM_CPU_DEVICES"}
        if dev != "auto":
            run_env["JAX_NUM_CPU_DEVICES"] = str(int(dev))
        if tree is not None:
            run_env["PYTHONPATH"] = tree
        wall, rc, err = _run(command(n, k, out_dir, tree, backend), run_env, cwd=tree)
        if rc != 0:
            raise RuntimeError(
                f"cameras={n} detect_every={k} devices={dev} tree={tree} backend={backend} "
                f"failed ({rc}):\n{err}"
            )
        summary = json.loads((out_dir / "summary.json").read_text())
        csvs = {p.name: p.read_bytes() for p in sorted(out_dir.glob("*.csv"))}
        shutil.rmtree(out_dir)
        run = summary.get("run", summary.get("metadata", {}))
        return wall, summary, csvs, run

    print(f"load average {os.getloadavg()}", file=sys.stderr)
    for v in [] if args.no_warm else variants:  # warm the cache for every variant
        run_variant(*v, "warm")
    results = {v: [] for v in variants}
    first_csvs = {}
    differ = set()
    loads = [os.getloadavg()[0]]
    for r in range(args.repeats):
        for v in variants:
            wall, summary, csvs, _ = run_variant(*v, f"r{r}")
            results[v].append((wall, summary))
            # cameras, detect_every, backend: every device count and tree must give the same CSVs
            key = (v[0], v[1], v[4])
            first_csvs.setdefault(key, csvs)
            if csvs != first_csvs[key]:
                differ.add(key)
                print(f"warning: CSVs differ for {v}", file=sys.stderr)
            print(f"{v} round {r}: {wall:.2f} s (load {os.getloadavg()[0]:.2f})", file=sys.stderr)
        loads.append(os.getloadavg()[0])

    rows = []
    for (n, k, dev, tree, backend), runs in results.items():
        walls = [w for w, _ in runs]
        med = statistics.median(walls)
        mid = sorted(runs, key=lambda x: x[0])[len(runs) // 2][1]
        timings = _find(mid, "timings_s") or {}
        # the upstream figure is for the whole clip (275 frames); a --max-frames run compares with its share
        upstream = UPSTREAM_S_PER_CAMERA * n * min(args.max_frames or CLIP_FRAMES, CLIP_FRAMES)
        upstream /= CLIP_FRAMES
        elapsed = _find(mid, "elapsed_s")
        rows.append(
            {
                "cameras": n if not args.mixed else ("all 3" if n == 0 else Path(cams[n - 1]).stem),
                "detect_every": k,
                "host_devices": dev,
                "devices_used": _find(mid, "devices"),
                "tree": tree,
                "backend": backend or _find(mid, "backend"),
                "wall_s": walls,
                "median_wall_s": round(med, 2),
                "upstream_s": None if args.mixed else round(upstream, 1),
                "speedup_vs_upstream": None if args.mixed else round(upstream / med, 2),
                "timings_s": timings,
                "elapsed_s": elapsed,
                "start_s": None
                if elapsed is None
                else round(sorted(walls)[len(walls) // 2] - elapsed, 2),
                "store_s": _find(mid, "store_s"),
                "first_step_s": _find(mid, "first_step_s"),
                "faces_embedded": _find(mid, "faces_embedded"),
                "camera_frames": _find(mid, "camera_frames"),
            }
        )
    same = {
        f"{n} cameras, detect every {k}, backend {b or 'default'}": (n, k, b) not in differ
        for n, k, b in first_csvs
    }
    print(
        "| cameras | --detect-every | host devices | backend | tree | median wall s | upstream s | speed-up "
        "| detect+SORT s | embed s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        t = row["timings_s"]
        print(
            f"| {row['cameras']} | {row['detect_every']} | {row['host_devices']} "
            f"({row['devices_used']}) | {row['backend']} | {row['tree'] or 'installed'} | {row['median_wall_s']} "
            f"| {row['upstream_s']} | {row['speedup_vs_upstream']}x | {t.get('detect_track_s')} "
            f"| {t.get('embed_s')} |"
        )
    mixed = _mixed_summary(rows) if args.mixed else None
    parts = None
    if args.parts and not args.mixed:
        row = next(r for r in rows if r["tree"] is None or r["tree"] == trees[0])
        parts = _parts(clip, row, int(row["devices_used"] or 1), args.max_frames or CLIP_FRAMES)
        print(json.dumps(parts, indent=1))
    if mixed:
        print(json.dumps(mixed, indent=1))
    payload = {
        "machine": machine(),
        "load_avg_1m": loads,
        "command": " ".join(sys.argv),
        "upstream": {"4_cameras_s": UPSTREAM_4_CAMERAS_S, "per_camera_s": UPSTREAM_S_PER_CAMERA},
        "rows": rows,
        "csvs_identical_across_devices": same,
        **({"mixed_vs_separate": mixed} if mixed else {}),
        **({"parts": parts} if parts else {}),
    }
    print(f"wrote {write_results(args.out, payload)}", file=sys.stderr)
    shutil.rmtree(work, ignore_errors=True)
    return 0


def _parts(clip: Path, row: dict, devices: int, frames: int, rounds: int = 3) -> dict:
    """The networks' own speed on the job's devices (module docstring, ``--parts``), against ``row``'s job."""
    os.environ["JAX_NUM_CPU_DEVICES"] = str(devices)
    import cv2
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxface.detector import letterbox
    from jaxface.job.config import EMBED_BATCH
    from jaxface.models.retinaface import RetinaFace
    from jaxface.pipeline import FacePipeline

    n = int(row["cameras"])
    pipe = FacePipeline(None)
    cap = cv2.VideoCapture(str(clip))
    decoded = []
    while len(decoded) < frames:
        ok, frame = cap.read()
        if not ok:
            break
        decoded.append(frame)
    cap.release()
    mean, mc = pipe.detector.model_config.mean_bgr, pipe.detector.model_config
    canvases = [letterbox([f] * n, f.shape[:2], mean) for f in decoded]
    valid = jnp.asarray(np.ones(n, bool))
    shard = pipe._camera_sharding(n)
    params = pipe.detector.params if shard is None else shard.params(pipe.detector.params)

    @jax.jit
    def heads(params, frames, hw):
        x = frames.astype(jnp.float32) - jnp.asarray(mc.mean_bgr, jnp.float32)
        return RetinaFace(mc).apply({"params": params}, x, valid_hw=hw)[0]

    def network():
        out = []
        for canvas, sizes in canvases:
            fd, hw = pipe.frames_to_device(canvas), jnp.asarray(sizes)
            if shard is not None:
                fd, hw, _ = shard.frames(fd, hw, valid)
            out.append(heads(params, fd, hw))
        jax.block_until_ready(out)

    def detect_sort():  # as the job's loop: placed, stepped, fetched
        state = pipe.init_state(n)
        for canvas, sizes in canvases:
            state, o = pipe._detect_track(
                pipe.frames_to_device(canvas), jnp.asarray(sizes), valid, state
            )
            jax.device_get((o.tracks, o.detections))

    faces = int(row["faces_embedded"] or EMBED_BATCH)
    det = pipe.detector.detect([decoded[0]])[0]
    flat = [(0, 0, j % max(len(det), 1)) for j in range(EMBED_BATCH)]

    first = SimpleNamespace(
        landmarks=np.asarray(det.landmarks)[None]
    )  # the first frame's faces, as one camera
    x, ok = jax.device_get(pipe.align_for_network(jnp.asarray(decoded[0][None]), flat, first))

    def embed():
        for start in range(0, faces, EMBED_BATCH):
            pipe.embed_network_inputs(x, ok, min(EMBED_BATCH, faces - start))

    timings = {}
    for name, fn in (
        ("detector_network_s", network),
        ("detect_sort_s", detect_sort),
        ("embed_s", embed),
    ):
        fn()  # compile
        timings[name] = []
    for _ in range(rounds):  # interleaved rounds
        for name, fn in (
            ("detector_network_s", network),
            ("detect_sort_s", detect_sort),
            ("embed_s", embed),
        ):
            t0 = time.perf_counter()
            fn()
            timings[name].append(time.perf_counter() - t0)
    med = {k: round(statistics.median(v), 3) for k, v in timings.items()}
    job = row.get("elapsed_s")
    own = med["detector_network_s"] + med["embed_s"]
    return {
        "cameras": n,
        "steps": len(canvases),
        "devices": devices,
        "faces": faces,
        "medians_s": med,
        "rounds_s": {k: [round(t, 3) for t in v] for k, v in timings.items()},
        "detect_sort_over_network": round(med["detect_sort_s"] / med["detector_network_s"], 3),
        "recogniser_faces_per_s": round(faces / med["embed_s"], 1),
        "job_elapsed_s": job,
        "job_over_networks_alone": None if not job else round(job / own, 3),
    }


def _mixed_cameras(clip: Path, folder: Path) -> list[str]:
    """The clip's first 100 frames at 1920x1080, 640x360 and 320x240 (mp4 files made here)."""
    import cv2

    folder.mkdir(parents=True)
    cap = cv2.VideoCapture(str(clip))
    frames = []
    while len(frames) < 100:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    out = []
    for name, (w, h) in (("big", (1920, 1080)), ("mid", (640, 360)), ("small", (320, 240))):
        path = folder / f"{name}.mp4"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (w, h))
        for frame in frames:
            writer.write(cv2.resize(frame, (w, h), interpolation=cv2.INTER_LINEAR))
        writer.release()
        out.append(str(path))
    return out


def _mixed_summary(rows) -> dict:
    """Per tree, --detect-every, host devices and backend: the mixed run's median wall time against the sum of its
    cameras' own runs, and against that sum minus the starts the mixed run saves (the two smallest of the alone
    runs' ``start_s``: one start is paid anyway)."""
    out = {}
    keys = sorted(
        {
            (r["tree"] or "installed", r["detect_every"], r["host_devices"], r["backend"])
            for r in rows
        }
    )
    for tree, k, dev, backend in keys:
        mine = [
            r
            for r in rows
            if ((r["tree"] or "installed"), r["detect_every"], r["host_devices"], r["backend"])
            == (tree, k, dev, backend)
        ]
        together = next(r for r in mine if r["cameras"] == "all 3")
        alone = [r for r in mine if r["cameras"] != "all 3"]
        total = sum(r["median_wall_s"] for r in alone)
        saved = sum(sorted(r["start_s"] or 0.0 for r in alone)[:-1])
        out[f"{tree}, detect every {k}, devices {dev}, {backend}"] = {
            "mixed_s": together["median_wall_s"],
            "separate_sum_s": round(total, 2),
            "separate_minus_saved_starts_s": round(total - saved, 2),
            "mixed_over_separate": round(together["median_wall_s"] / total, 3),
            "mixed_over_separate_minus_starts": round(
                together["median_wall_s"] / (total - saved), 3
            ),
        }
    return out


def _find(obj, key):
    """``key`` anywhere in a nested summary (its layout belongs to the runner)."""
    if isinstance(obj, dict):
        if key in obj:
            return obj[key]
        for v in obj.values():
            hit = _find(v, key)
            if hit is not None:
                return hit
    return None


if __name__ == "__main__":
    sys.exit(main())
