"""Helpers shared by the experiments: medians, peak memory, machine description, workers, JSON output.

Every experiment is a module run from the repository root (``python -m experiments.NAME``) and writes its current
result to ``experiments/results/NAME.json`` (:func:`write_results`).
"""

import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

# glibc malloc returns multi-MB buffers to the OS and faults them in again on every call on these VMs
# (../shared/docs/ENGINEERING.md section 1); every contender in every benchmark runs with the same setting.
MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": "33554432", "MALLOC_TRIM_THRESHOLD_": "4294967296"}
ROOT = (
    Path(__file__).resolve().parent.parent
)  # the repository root (python -m experiments.NAME runs from here)
RESULTS = ROOT / "experiments" / "results"


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def median(xs):
    return float(statistics.median(xs))


def machine() -> dict:
    import jax

    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "load_avg_1m": os.getloadavg()[0],
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0]),
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }


def run_worker(module: str, args: list[str]) -> dict:
    """Run ``python -m MODULE --worker ARGS`` in a fresh process from the repository root (own compile cache, own
    peak memory); returns the JSON of its last output line."""
    env = {**os.environ, **MALLOC_ENV}
    out = subprocess.run(
        [sys.executable, "-m", module, "--worker", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    if out.returncode != 0:
        raise RuntimeError(f"worker {args} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def write_results(name: str, payload: dict) -> Path:
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2))
    return path


def hamilton_frames(count: int | None = None) -> list:
    """Up to ``count`` BGR frames (all when None) of the 640x360 hamilton clip in ../shared; [] when it is absent."""
    import cv2

    from jaxface._shared import shared_path

    video = shared_path("data", "videos", "fr_short_hamilton_clip.mp4")
    frames = []
    if video is not None:
        cap = cv2.VideoCapture(str(video))
        while count is None or len(frames) < count:
            ok, f = cap.read()
            if not ok:
                break
            frames.append(f)
        cap.release()
    return frames


def alternate(fns: dict, rounds: int) -> dict:
    """Call every compiled variant once per round, in turn; per-call wall and process-CPU seconds."""
    import jax

    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            c0, t0 = time.process_time(), time.perf_counter()
            jax.block_until_ready(f())
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return {"wall": wall, "cpu": cpu}


GALLERY_PEOPLE = ("lin_manuel_miranda", "alex_lacamoire", "obama")


def small_gallery(pipe, path, people=GALLERY_PEOPLE):
    """A gallery at ``path`` of ``people`` from ../shared/data/identities, each photo with exactly one face enrolled
    with ``pipe``'s detector and recogniser (the hamilton clip's people, and one who is not in it)."""
    from jaxface._shared import shared_path
    from jaxface.gallery import Gallery
    from jaxface.images import read_image

    gallery = Gallery.create(path, pipe.recognizer.identity)
    for person in people:
        for photo in sorted(shared_path("data", "identities", person).iterdir()):
            image, _ = read_image(photo)
            det = pipe.detector.detect([image])[0]
            if len(det) == 1:
                gallery.add_photo(
                    person, pipe.recognizer.embed_image(image, det.landmarks)[0], str(photo)
                )
    return gallery
