"""Whole-process time of every command: cache off, cold cache (empty folder) and warm cache.

    python -m experiments.bench_startup [--repeats 3] [--weights DIR] [--only tracker88,track1]

Each command runs as its users run it (``python -m tracking ...``, ``python -m jaxface ...``), in a
fresh process, with the persistent compilation cache turned off (``JAXFACE_CACHE=off``), on with
an empty folder (cold: compiles and writes the cache) and on with the folder the cold run filled
(warm). Every repeat runs the three modes back to back on a new folder; medians over repeats of the
wall time and of the CPU time (user + sys of the child, less sensitive to other jobs on a shared
machine). ``tracker88`` also runs the project's numpy SORT loop (experiments/sort_numpy_loop.py) on
the same 88 streams in the same repeat, and reports the tracker's own phase timings. ``track1`` is a one-frame
``jaxface track`` timed from starting the process to the end of its job's first step (experiments._first_step).
Results go to experiments/results/bench_startup.json.
"""

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from experiments._common import MALLOC_ENV, ROOT, machine, median, write_results

REFERENCE_SORT_11_S = (
    5.8  # the reference SORT on the 11 MOT15 sequences (issue 13, its author's figure)
)
# the reference SORT over the same 88 streams, whole process, timed on this machine kind (issue 23; target: warm >= 10x)
REFERENCE_SORT_88_S = 68.1


def _shared(*parts):
    from jaxface._shared import shared_path

    path = shared_path(*parts)
    if path is None:
        raise SystemExit(f"needs the shared data folder: {'/'.join(parts)} not found")
    return Path(path)


def _timed(argv, env, cwd=ROOT, first_step_file: "Path | None" = None):
    """(wall s, cpu s) of one process; with ``first_step_file`` (a command run through experiments._first_step)
    also the seconds from starting it to the end of its job's first step."""
    if first_step_file is not None:
        env = {**env, "JAXFACE_FIRST_STEP_FILE": str(first_step_file)}
        first_step_file.unlink(missing_ok=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    launched = time.time()
    start = time.perf_counter()
    done = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if done.returncode != 0:
        raise RuntimeError(
            f"{' '.join(map(str, argv))[:300]} failed ({done.returncode}):\n{done.stderr[-2000:]}"
        )
    if first_step_file is None:
        return wall, cpu
    return wall, cpu, float(first_step_file.read_text()) - launched


def _setup(work: Path, weights: "Path | None"):
    """Inputs of every command in ``work``: converted weights, a gallery, 88 MOT15 streams."""
    env = {**os.environ, **MALLOC_ENV, "JAXFACE_CACHE": "off"}
    if weights is None:
        from weights_convert.__main__ import convert_file

        weights = work / "weights"
        source = _shared("weights")
        convert_file("retinaface", source / "retinaface_mnet025.pth", weights, name="retinaface")
        convert_file(
            "mobilefacenet",
            source / "mobilefacenet_foamliu_112x112.pt",
            weights,
            name="mobilefacenet",
        )
    people = work / "people"
    people.mkdir()
    identities = _shared("data", "identities")
    for person in sorted(p for p in identities.iterdir() if p.is_dir())[:3]:
        (people / person.name).symlink_to(person)
    gallery = work / "people.db"
    _timed(
        [sys.executable, "-m", "jaxface", "enroll", people, "--gallery", gallery]
        + ["--weights", weights],
        env,
    )
    mot = _shared("data", "mot15")
    streams = work / "mot88"
    for copy in range(8):
        for sequence in sorted(p for p in mot.iterdir() if (p / "det.txt").exists()):
            folder = streams / f"{sequence.name}_{copy}"
            folder.mkdir(parents=True)
            (folder / "det.txt").symlink_to(sequence / "det.txt")
    det88 = sorted(streams.glob("*/det.txt"))
    photo = _shared("data", "photos", "fr_two_people.jpg")
    import cv2

    crop = work / "crop.png"
    cv2.imwrite(str(crop), cv2.resize(cv2.imread(str(photo)), (112, 112)))
    return {
        "weights": weights,
        "gallery": gallery,
        "people": people,
        "det88": det88,
        "det1": [mot / "TUD-Campus" / "det.txt"],
        "photo": photo,
        "crop": crop,
        "clip": _shared("data", "videos", "fr_short_hamilton_clip.mp4"),
    }


def _commands(inputs):
    py = sys.executable
    w = ["--weights", inputs["weights"]]
    return {
        "tracker1": lambda out: [py, "-m", "tracking", *inputs["det1"], "--out", out],
        "tracker88": lambda out: (
            [py, "-m", "tracking", *inputs["det88"], "--out", out]
            + ["--summary-json", out / "summary.json"]
        ),
        "detect": lambda out: (
            [py, "-m", "jaxface", "detect", inputs["photo"], *w] + ["--json", out / "faces.json"]
        ),
        "identify": lambda out: (
            [py, "-m", "jaxface", "identify", inputs["photo"], *w]
            + ["--gallery", inputs["gallery"]]
        ),
        "embed": lambda out: (
            [py, "-m", "jaxface", "embed", "--aligned", inputs["crop"], *w]
            + ["--out", out / "e.npy"]
        ),
        "enroll": lambda out: (
            [py, "-m", "jaxface", "enroll", inputs["people"], *w] + ["--gallery", out / "g.db"]
        ),
        "track": lambda out: (
            [py, "-m", "jaxface", "track", inputs["clip"], *w]
            + ["--gallery", inputs["gallery"], "--out", out / "t", "--max-frames", "30", "--quiet"]
        ),
        # the start to the job's first step (issue 23: <= 1.5 s warm), through experiments._first_step
        "track1": lambda out: (
            [py, "-m", "experiments._first_step", "track", inputs["clip"], *w]
            + ["--gallery", inputs["gallery"], "--out", out / "t", "--max-frames", "1", "--quiet"]
        ),
    }


# commands timed to their first step too (run through experiments._first_step)
FIRST_STEP = {"track1"}
# modes of every command
MODES = ("off", "cold", "warm")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--weights", type=Path, default=None, help="converted weights (default: convert)"
    )
    parser.add_argument("--only", default=None, help="comma-separated command names")
    args = parser.parse_args(argv)

    load_start = os.getloadavg()
    work = Path(tempfile.mkdtemp(prefix="bench_startup_"))
    try:
        inputs = _setup(work, args.weights)
        commands = _commands(inputs)
        names = args.only.split(",") if args.only else list(commands)
        env = {**os.environ, **MALLOC_ENV}
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        results = {name: {m: [] for m in MODES} for name in names}
        if "tracker88" in results:
            results["tracker88"]["numpy"] = []
        help_runs = {"python -m tracking --help": [], "python -m jaxface --help": []}
        run_index = 0
        failures = []
        for repeat in range(args.repeats):
            for argv_help, walls in zip(
                (
                    [sys.executable, "-m", "tracking", "--help"],
                    [sys.executable, "-m", "jaxface", "--help"],
                ),
                help_runs.values(),
                strict=True,
            ):
                walls.append(_timed(argv_help, env)[0])
            for name in names:
                cache = work / f"cache_{name}_{repeat}"
                for mode in MODES:
                    run_index += 1
                    out = work / f"out{run_index}"
                    out.mkdir()
                    mode_env = {**env, "JAXFACE_CACHE": "off" if mode == "off" else str(cache)}
                    first_step = work / "first_step" if name in FIRST_STEP else None
                    try:
                        timed = _timed(commands[name](out), mode_env, first_step_file=first_step)
                    except RuntimeError as error:  # reported, the other runs go on
                        print(f"[{repeat}] {name} {mode} FAILED: {error}", file=sys.stderr)
                        failures.append({"command": name, "mode": mode, "error": str(error)})
                        break
                    wall, cpu = timed[:2]
                    record = {"wall_s": round(wall, 3), "cpu_s": round(cpu, 3)}
                    if first_step is not None:
                        record["first_step_s"] = round(timed[2], 3)
                    if mode == "cold":
                        entries = list(cache.glob("*.xla"))
                        record["entries"] = len(entries)
                        record["cache_mb"] = round(sum(e.stat().st_size for e in entries) / 1e6, 2)
                    if mode == "warm":  # entries it had to write: programs that changed
                        cold_entries = results[name]["cold"][-1]["entries"]
                        record["misses"] = len(list(cache.glob("*.xla"))) - cold_entries
                    if name == "tracker88":
                        summary = json.loads((out / "summary.json").read_text())
                        timings = summary.get("timings", {})
                        record["phases"] = {k: v for k, v in timings.items() if k.endswith("_s")}
                    results[name][mode].append(record)
                    print(
                        f"[{repeat}] {name:10s} {mode:5s} {wall:7.2f} s wall {cpu:6.2f} s cpu"
                        + (f" ({record['misses']} misses)" if "misses" in record else "")
                        + (
                            f", first step at {record['first_step_s']:.2f} s"
                            if "first_step_s" in record
                            else ""
                        )
                    )
                if name == "tracker88":
                    out = work / f"numpy{repeat}"
                    wall, cpu = _timed(
                        [sys.executable, "-m", "experiments.sort_numpy_loop", *inputs["det88"]]
                        + ["--out", out],
                        env,
                    )
                    results[name]["numpy"].append(
                        {"wall_s": round(wall, 3), "cpu_s": round(cpu, 3)}
                    )
                    print(f"[{repeat}] {name:10s} numpy {wall:7.2f} s wall {cpu:6.2f} s cpu")
    finally:
        shutil.rmtree(work, ignore_errors=True)

    summary = {}
    for name, modes in results.items():
        row = {}
        for mode, runs in modes.items():
            if not runs:
                continue
            row[mode] = {
                "wall_s": median([r["wall_s"] for r in runs]),
                "cpu_s": median([r["cpu_s"] for r in runs]),
            }
            if mode == "cold":
                row[mode]["entries"] = runs[-1]["entries"]
                row[mode]["cache_mb"] = runs[-1]["cache_mb"]
            if mode == "warm":
                row[mode]["misses_per_run"] = [r["misses"] for r in runs]
            if all("first_step_s" in r for r in runs):
                row[mode]["first_step_s"] = median([r["first_step_s"] for r in runs])
                row[mode]["first_step_runs_s"] = [r["first_step_s"] for r in runs]
            if name == "tracker88" and mode != "numpy":
                phases = [r["phases"] for r in runs]
                row[mode]["phases_s"] = {
                    k: median([p[k] for p in phases])
                    for k in ("read_s", "track_s", "write_s")
                    if all(k in p for p in phases)
                }
        if "off" in row and "warm" in row and "cold" in row:
            row["warm_speedup_wall"] = round(row["off"]["wall_s"] / row["warm"]["wall_s"], 2)
            row["warm_speedup_cpu"] = round(row["off"]["cpu_s"] / row["warm"]["cpu_s"], 2)
        summary[name] = row
    if "warm" in summary.get("tracker88", {}):
        warm = summary["tracker88"]["warm"]["wall_s"]
        summary["tracker88"]["vs_reference_sort"] = {
            "reference_11_sequences_s": REFERENCE_SORT_11_S,
            "reference_scaled_to_88_streams_s": 8 * REFERENCE_SORT_11_S,
            "warm_speedup_vs_reference_scaled": round(8 * REFERENCE_SORT_11_S / warm, 2),
            "reference_88_streams_measured_s": REFERENCE_SORT_88_S,
            "cold_speedup_vs_reference_measured": round(
                REFERENCE_SORT_88_S / summary["tracker88"]["cold"]["wall_s"], 2
            ),
            "warm_speedup_vs_reference_measured": round(REFERENCE_SORT_88_S / warm, 2),
            "warm_speedup_vs_numpy_loop": round(summary["tracker88"]["numpy"]["wall_s"] / warm, 2),
        }
    payload = {
        "machine": machine(),
        "load_avg_start": load_start,
        "load_avg_end": os.getloadavg(),
        "repeats": args.repeats,
        "help": {k: median(v) for k, v in help_runs.items()},
        "commands": summary,
        "runs": results,
        "failures": failures,
    }
    path = write_results("bench_startup", payload)
    print()
    print(
        "| command | cache off s | cold cache s | warm cache s | warm vs off (wall / cpu) | entries |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for name, row in summary.items():
        if "warm_speedup_wall" not in row:
            continue
        print(
            f"| {name} | {row['off']['wall_s']:.2f} | {row['cold']['wall_s']:.2f} | "
            f"{row['warm']['wall_s']:.2f} | {row['warm_speedup_wall']:.2f}x / "
            f"{row['warm_speedup_cpu']:.2f}x | {row['cold']['entries']} |"
        )
    print(
        json.dumps(
            {k: v for k, v in payload.items() if k in ("help", "load_avg_start", "load_avg_end")}
        )
    )
    for name, row in summary.items():
        steps = {
            m: v["first_step_s"]
            for m, v in row.items()
            if isinstance(v, dict) and "first_step_s" in v
        }
        if steps:
            print(f"{name}: start to the first step (median s): {json.dumps(steps)}")
    if "vs_reference_sort" in summary.get("tracker88", {}):
        print(json.dumps(summary["tracker88"], indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
