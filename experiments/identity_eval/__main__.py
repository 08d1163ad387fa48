"""Identity P/R/F with and without tracking on the YouTube Faces clips (protocol: docs/identity_eval.md).

    python -m experiments.identity_eval [--weights DIR] [--out experiments/results/identity_eval]
                                        [--scales 1,1/3] [--max-frames N] [--quick] [--no-plots]

Writes ``results.json``, ``summary.md`` and PNG plots (when matplotlib, the ``report`` extra, is installed) to
``--out``. The gallery (enrolment frames + identities/) is cached under ``~/.cache/jaxface/identity_eval/`` keyed by
the weights and the enrolled files (``--fresh-gallery`` rebuilds it); nothing derived from the data is written into
the repository except the metrics.
"""

import argparse
import hashlib
import json
import os
import sys
import time
from fractions import Fraction
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
DEFAULT_OUT = REPO / "experiments" / "results" / "identity_eval"
PROTOCOL_VERSION = 1
PROTOCOL_THRESHOLD = (
    0.35  # the upstream calibration's (foamliu); the library's own default is the gallery's
)
TRACK_THRESHOLDS = (0.20, 0.25, 0.30, 0.35, 0.40, 0.44, 0.50, 0.55, 0.60)
FRAME_THRESHOLDS = tuple(
    sorted({round(0.1 + 0.025 * i, 3) for i in range(25)} | set(TRACK_THRESHOLDS))
)  # offline
RECOGNIZE_EVERY = (1, 2, 5, 10)


def parse_scales(text: str) -> list[float]:
    return [float(Fraction(s.strip())) for s in text.split(",") if s.strip()]


def scale_label(scale: float) -> str:
    frac = Fraction(scale).limit_denominator(12)
    return (
        "native" if scale == 1.0 else f"1/{frac.denominator}" if frac.numerator == 1 else str(frac)
    )


# Variants of jaxface's own method, tried where the recall goes missing (scales below 1). Each is a set of
# PipelineConfig overrides; "upsample" is the pipeline's own ``scale`` option applied to the small camera frames.
VARIANTS = (
    ("baseline", {}),
    ("retry_unknown", {"retry_unknown": True}),
    ("min_hits=1", {"min_hits": 1}),
    ("min_hits=2", {"min_hits": 2}),
    ("max_age=3", {"max_age": 3}),
    ("min_face_score=0.3", {"min_face_score": 0.3}),
    ("min_face_score=0.2", {"min_face_score": 0.2}),
    ("threshold=0.30", {"threshold": 0.30}),
    ("recognize_every=1", {"recognize_every": 1}),
    ("upsample x2", {"upsample": 2.0}),
    ("upsample x3", {"upsample": 3.0}),
    ("min_hits=1 + retry_unknown", {"min_hits": 1, "retry_unknown": True}),
    (
        "min_hits=1 + retry_unknown + min_face_score=0.3",
        {"min_hits": 1, "retry_unknown": True, "min_face_score": 0.3},
    ),
    ("upsample x2 + retry_unknown", {"upsample": 2.0, "retry_unknown": True}),
    (
        "upsample x2 + retry_unknown + min_face_score=0.9",
        {"upsample": 2.0, "retry_unknown": True, "min_face_score": 0.9},
    ),
    (
        "upsample x2 + min_hits=1 + retry_unknown",
        {"upsample": 2.0, "min_hits": 1, "retry_unknown": True},
    ),
    (
        "upsample x3 + min_hits=1 + retry_unknown",
        {"upsample": 3.0, "min_hits": 1, "retry_unknown": True},
    ),
    # prototype of a library change (not an option yet): enlarge with INTER_LINEAR instead of INTER_AREA
    ("[proto] linear upsample x2", {"upsample_linear": 2.0}),
    ("[proto] linear upsample x3", {"upsample_linear": 3.0}),
    (
        "[proto] linear upsample x2 + min_hits=1 + retry_unknown",
        {"upsample_linear": 2.0, "min_hits": 1, "retry_unknown": True},
    ),
    # prototype: min_hits=0, a track reported from its birth frame (PipelineConfig refuses 0; SortConfig takes it)
    ("[proto] min_hits=0", {"sort_min_hits": 0}),
    (
        "[proto] upsample x2 + retry_unknown + min_hits=0",
        {"upsample": 2.0, "retry_unknown": True, "sort_min_hits": 0},
    ),
)


# At native resolution the faces are easy; what is left is an unlabelled face named by the gallery (extra FPs).
NATIVE_VARIANTS = (
    ("baseline", {}),
    ("threshold=0.50", {"threshold": 0.50}),
    ("min_face_score=0.9", {"min_face_score": 0.9}),
    ("min_face_score=0.97", {"min_face_score": 0.97}),
    ("min_hits=1 + retry_unknown", {"min_hits": 1, "retry_unknown": True}),
    ("[proto] min_hits=0", {"sort_min_hits": 0}),
)


def _input_key(over: dict):
    """(upsample, interpolation) of a variant: its camera input condition."""
    if "upsample_linear" in over:
        return over["upsample_linear"], "linear"
    if "upsample" in over:
        return over["upsample"], "area"
    return None, "area"


def _file_digest(paths) -> str:
    h = hashlib.sha256()
    for p in sorted(str(p) for p in paths):
        st = os.stat(p)
        h.update(f"{Path(p).name}:{st.st_size}\n".encode())
    return h.hexdigest()


def gallery_cache_path(clips, models, distractors: bool) -> Path:
    from jaxface._shared import shared_path

    files = [c.frames[i] for c in clips for i in c.enrol_indices]
    if distractors:
        ident = shared_path("data", "identities")
        files += [p for p in ident.rglob("*") if p.is_file()] if ident else []
    key = hashlib.sha256(
        json.dumps(
            {
                "protocol": PROTOCOL_VERSION,
                "files": _file_digest(files),
                "n": len(files),
                "recognizer": models.recognizer.identity,
                "detector": models.detector.meta.get("source_sha256"),
                "distractors": distractors,
            },
            sort_keys=True,
        ).encode()
    ).hexdigest()[:16]
    root = (
        Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "jaxface" / "identity_eval"
    )
    return root / f"gallery-{key}.db"


def open_gallery(clips, models, *, distractors: bool, fresh: bool, log):
    from jaxface.gallery import Gallery

    from .data import build_gallery

    path = gallery_cache_path(clips, models, distractors)
    report_path = path.with_suffix(".json")
    if path.exists() and report_path.exists() and not fresh:
        log(f"gallery: cached {path}")
        return Gallery.open(path, models.recognizer.identity), json.loads(report_path.read_text())
    path.parent.mkdir(parents=True, exist_ok=True)
    for p in (path, report_path):
        if p.exists():
            p.unlink()
    t0 = time.perf_counter()
    tmp = path.with_suffix(".partial")
    if tmp.exists():
        tmp.unlink()
    gallery, report = build_gallery(
        tmp, clips, models.detector, models.recognizer, distractors=distractors
    )
    gallery.close()
    os.replace(tmp, path)
    info = {**report.to_json(), "build_s": round(time.perf_counter() - t0, 1)}
    report_path.write_text(json.dumps(info, indent=1, default=str))
    log(f"gallery: built in {info['build_s']} s -> {path}")
    return Gallery.open(path, models.recognizer.identity), info


def _scored(score) -> dict:
    return {
        "total": score["total"].to_json(),
        "clips": [s.counts.to_json() for s in score["clips"]],
    }


def evaluate_scale(
    models,
    gallery,
    clips,
    cams,
    scale: float,
    *,
    threshold: float,
    sweeps: bool,
    variants: bool,
    log,
    idnet: str | None = None,
) -> dict:
    """Every measurement at one scale: per-frame mode (+ threshold sweep offline), tracking (+ recognize_every and
    threshold sweeps), the recall breakdown, and (below native) the method variants."""
    from jaxface.job.config import PipelineConfig

    from . import protocol, scoring

    labels = [(c.eval_boxes(len(cam)), c.person) for c, cam in zip(clips, cams)]
    persons = [c.person for c in clips]
    out = {"scale": scale, "label": scale_label(scale), "threshold": threshold}
    out["processed_size_hw"] = list(protocol.scaled_hw(cams[0].shape[1:3], scale))

    t0 = time.perf_counter()
    pf = protocol.run_per_frame(models, gallery, cams, scale=scale)
    preds = protocol.per_frame_predictions(pf["records"], pf["people"], threshold)
    out["per_frame"] = {
        **_scored(scoring.score_all(labels, preds)),
        "timing": {
            "camera_frames_per_s": pf["camera_frames_per_s"],
            "first_step_s": round(pf["first_step_s"], 2),
            "camera_frames": pf["camera_frames"],
        },
        "detector_truncated_frames": pf["truncated_frames"],
    }
    log(
        f"[{out['label']}] per-frame  {_fmt(out['per_frame']['total'])}  ({time.perf_counter() - t0:.0f} s)"
    )
    if sweeps:
        out["per_frame_threshold_sweep"] = [
            {
                "threshold": th,
                **scoring.score_all(
                    labels, protocol.per_frame_predictions(pf["records"], pf["people"], th)
                )["total"].to_json(),
            }
            for th in FRAME_THRESHOLDS
        ]

    inputs = {}

    def camera_input(over: dict):
        key = _input_key(over)
        if key not in inputs:
            inputs.clear()  # keep at most one enlarged copy of the footage in memory
            inputs[key] = protocol.camera_input(cams, scale, *key)
        return inputs[key]

    def track(cfg_over: dict, tag: str):
        over = {"threshold": threshold, **cfg_over}
        over.pop("upsample", None)
        over.pop("upsample_linear", None)
        sort_min_hits = over.pop("sort_min_hits", None)
        t1 = time.perf_counter()
        frames, back, pipe_scale = camera_input(cfg_over)
        res = protocol.run_tracking(
            models,
            gallery,
            frames,
            PipelineConfig(scale=pipe_scale, **over),
            back=back,
            sort_min_hits=sort_min_hits,
        )
        score = scoring.score_all(labels, res["predictions"])
        filled = scoring.score_all(
            labels, protocol.backfill(res["rows"], res["lengths"], res["back"])
        )
        rep = res["report"]
        entry = {
            **_scored(score),
            "backfill": filled["total"].to_json(),
            "config": {**cfg_over},
            "timing": {
                "camera_frames_per_s": rep.get("camera_frames_per_s"),
                "steady_camera_frames_per_s": rep.get("steady_camera_frames_per_s"),
                "first_step_s": rep.get("first_step_s"),
                "faces_embedded": rep.get("faces_embedded"),
                "elapsed_s": rep.get("elapsed_s"),
            },
        }
        log(
            f"[{out['label']}] {tag:<48} {_fmt(entry['total'])}  "
            f"{entry['timing']['steady_camera_frames_per_s']} cf/s ({time.perf_counter() - t1:.0f} s)"
        )
        return entry, score, res

    base, base_score, base_res = track({}, "tracking (recognize_every=5)")
    out["tracking"] = base
    out["breakdown"] = _breakdown(
        protocol, base_score, pf, labels, persons, threshold, 0.5, base_res
    )
    if sweeps:
        out["recognize_every_sweep"] = []
        for n in RECOGNIZE_EVERY:
            entry = (
                base
                if n == 5
                else track({"recognize_every": n}, f"tracking recognize_every={n}")[0]
            )
            out["recognize_every_sweep"].append({"recognize_every": n, **entry})
        # throughput on a shared machine is noisy: a second pass in reverse order, best of the two kept
        for e in reversed(out["recognize_every_sweep"]):
            again = track(
                {"recognize_every": e["recognize_every"]},
                f"(timing) recognize_every={e['recognize_every']}",
            )[0]
            t, t2 = e["timing"], again["timing"]
            t["steady_camera_frames_per_s_runs"] = [
                t["steady_camera_frames_per_s"],
                t2["steady_camera_frames_per_s"],
            ]
            t["steady_camera_frames_per_s"] = max(
                v or 0 for v in t["steady_camera_frames_per_s_runs"]
            )
        out["tracking_threshold_sweep"] = []
        for th in TRACK_THRESHOLDS:
            entry = (
                base
                if abs(th - threshold) < 1e-9
                else track({"threshold": th}, f"tracking threshold={th:.2f}")[0]
            )
            out["tracking_threshold_sweep"].append({"threshold": th, **entry})
    if variants:
        # the per-frame mode with the detector input enlarged as in the upsample variants: a like-for-like
        # comparison, and the per-frame records that the breakdown of those variants needs
        pf_up, out["per_frame_upsampled"] = {}, []
        variant_list = VARIANTS if scale < 1.0 else NATIVE_VARIANTS
        for key in sorted({_input_key(v) for _, v in variant_list} - {(None, "area")}):
            frames, back, pipe_scale = camera_input(
                {"upsample" if key[1] == "area" else "upsample_linear": key[0]}
            )
            pf_up[key] = protocol.run_per_frame(
                models, gallery, frames, scale=pipe_scale, back=back
            )
            sc = scoring.score_all(
                labels,
                protocol.per_frame_predictions(
                    pf_up[key]["records"], pf_up[key]["people"], threshold
                ),
            )
            out["per_frame_upsampled"].append(
                {
                    "upsample": key[0],
                    "interpolation": key[1],
                    **_scored(sc),
                    "timing": {"camera_frames_per_s": pf_up[key]["camera_frames_per_s"]},
                }
            )
            log(
                f"[{out['label']}] per-frame upsample x{key[0]:g} ({key[1]}){'':<20} {_fmt(sc['total'].to_json())}"
            )
        out["variants"] = []
        extra = (
            ()
            if idnet is None
            else (
                ("idnet link", {"idnet": idnet}),
                (
                    "idnet link + min_hits=1 + retry_unknown",
                    {"idnet": idnet, "min_hits": 1, "retry_unknown": True},
                ),
            )
        )
        if scale >= 1.0:
            extra = ()
        for name, over in variant_list + extra:
            if name == "baseline":
                entry, score, res = base, base_score, base_res
            else:
                entry, score, res = track(over, name)
            key = _input_key(over)
            records = pf if key[0] is None else pf_up[key]
            bd = _breakdown(
                protocol,
                score,
                records,
                labels,
                persons,
                over.get("threshold", threshold),
                over.get("min_face_score", 0.5),
                res,
            )
            out["variants"].append({"name": name, **entry, "breakdown": bd["total"]})
    return out


def _breakdown(protocol, score, pf, labels, persons, threshold, min_face_score, res=None) -> dict:
    bd = protocol.breakdown(
        [s.outcomes for s in score["clips"]],
        pf["records"],
        [b for b, _ in labels],
        persons,
        pf["people"],
        threshold,
        min_face_score,
        None if res is None else res["landmark_centres"],
    )
    sims = np.asarray(bd.pop("true_person_similarity"), np.float64)
    edges = np.linspace(-0.2, 1.0, 25)
    hist, _ = np.histogram(sims, bins=edges)
    bd["true_person_similarity_hist"] = {
        "edges": edges.round(3).tolist(),
        "counts": hist.tolist(),
        "n": int(sims.size),
        "median": float(np.median(sims)) if sims.size else None,
        "below_threshold": int((sims < threshold).sum()),
    }
    return bd


def _fmt(t: dict) -> str:
    def f(v):
        return "  -  " if v is None else f"{v:.3f}"

    return (
        f"P {f(t['precision'])} R {f(t['recall'])} F {f(t['f'])} rate {f(t['recognition_rate'])} "
        f"(TP {t['tp']} FP {t['fp_wrong']}+{t['fp_extra']} FN {t['fn_missed']}+{t['fn_unknown']})"
    )


def run(args, log=print) -> dict:
    import jax

    from .data import load_clips
    from .protocol import Models

    t_start = time.perf_counter()
    clips = load_clips()
    models = Models(args.weights)
    gallery, enrol = open_gallery(
        clips, models, distractors=not args.no_distractors, fresh=args.fresh_gallery, log=log
    )
    cams = [c.eval_frames(args.max_frames) for c in clips]
    log(
        f"clips: {[f'{c.name}: {len(c.frames)} frames, enrol {c.enrol_indices}, eval {len(cam)}' for c, cam in zip(clips, cams)]}"
    )
    results = {
        "protocol_version": PROTOCOL_VERSION,
        "clips": [
            {
                "name": c.name,
                "person": c.person,
                "frames": len(c.frames),
                "enrol_frames": c.enrol_indices,
                "eval_first": c.eval_start,
                "eval_frames": len(cam),
                "label_size_px": [
                    float((c.boxes[:, 2] - c.boxes[:, 0]).min()),
                    float((c.boxes[:, 2] - c.boxes[:, 0]).max()),
                ],
            }
            for c, cam in zip(clips, cams)
        ],
        "threshold": args.threshold,
        "gallery": {
            "people": gallery.people(),
            "library_default_threshold": gallery.threshold,
            "enrolment": enrol,
        },
        "machine": {
            "cores": os.cpu_count(),
            "load_avg_1m_start": os.getloadavg()[0],
            "jax": jax.__version__,
            "backend": jax.default_backend(),
            "date": time.strftime("%Y-%m-%d %H:%M"),
        },
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "scales": [],
    }
    for scale in parse_scales(args.scales):
        results["scales"].append(
            evaluate_scale(
                models,
                gallery,
                clips,
                cams,
                scale,
                threshold=args.threshold,
                sweeps=not args.quick,
                variants=not args.quick,
                log=log,
                idnet=None if args.idnet is None else str(args.idnet),
            )
        )
    if not args.quick and any(s["scale"] < 1 for s in results["scales"]):
        # the recommended variant at native too, to check it costs nothing where the baseline is already right
        native = next((s for s in results["scales"] if s["scale"] == 1.0), None)
        if native is not None:
            results["recommended_at_native"] = _recommended_native(
                models, gallery, clips, cams, results, log
            )
    results["threshold"] = args.threshold
    results = _relative_paths(results)
    results["machine"]["load_avg_1m_end"] = os.getloadavg()[0]
    results["elapsed_s"] = round(time.perf_counter() - t_start, 1)
    return results


def _relative_paths(results: dict) -> dict:
    """The results with the shared folder and the repository written as ``shared/`` and ``./`` (no machine paths)."""
    from jaxface._shared import shared_dir

    text = json.dumps(results, default=str)
    root = shared_dir()
    if root is not None:
        text = text.replace(str(root.resolve()) + "/", "shared/").replace(
            str(root) + "/", "shared/"
        )
    return json.loads(text.replace(str(REPO) + "/", "./"))


def recommended_variant(results: dict) -> dict | None:
    """The best variant by F at the first scale below native, among pipeline options (prototypes left out)."""
    small = [s for s in results["scales"] if s["scale"] < 1 and s.get("variants")]
    if not small:
        return None
    options = [v for v in small[0]["variants"] if not v["name"].startswith("[proto]")]
    return max(options, key=lambda v: v["total"]["f"] or 0.0)


def _recommended_native(models, gallery, clips, cams, results, log) -> dict:
    from jaxface.job.config import PipelineConfig

    from . import protocol, scoring

    best = recommended_variant(results)
    over = dict(best["config"])
    up = over.pop("upsample", None) or over.pop("upsample_linear", None)
    over.pop("sort_min_hits", None)
    labels = [(c.eval_boxes(len(cam)), c.person) for c, cam in zip(clips, cams)]
    # at native the frames already have the detector's resolution; the upsampling part is left out there
    res = protocol.run_tracking(
        models, gallery, cams, PipelineConfig(**{"threshold": results["threshold"], **over})
    )
    sc = scoring.score_all(labels, res["predictions"])
    entry = {
        "name": best["name"],
        "config_at_native": over,
        "upsample_dropped": up,
        **_scored(sc),
        "timing": {"steady_camera_frames_per_s": res["report"].get("steady_camera_frames_per_s")},
    }
    log(f"[native] recommended ({best['name']}, no upsampling) {_fmt(entry['total'])}")
    return entry


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.identity_eval", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument(
        "--weights", type=Path, default=None, help="converted weights dir (default: the user cache)"
    )
    ap.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default: {DEFAULT_OUT})"
    )
    ap.add_argument(
        "--scales", default="1,1/3", help="camera-frame scales to evaluate (default: 1,1/3)"
    )
    ap.add_argument(
        "--threshold",
        type=float,
        default=PROTOCOL_THRESHOLD,
        help=f"gallery cosine threshold of both modes (default: {PROTOCOL_THRESHOLD}, the calibration's)",
    )
    ap.add_argument(
        "--max-frames", type=int, default=None, help="evaluate only the first N frames of each clip"
    )
    ap.add_argument(
        "--quick",
        action="store_true",
        help="only the two modes at the default settings (no sweeps)",
    )
    ap.add_argument(
        "--no-distractors", action="store_true", help="leave identities/ out of the gallery"
    )
    ap.add_argument("--fresh-gallery", action="store_true", help="rebuild the cached gallery")
    ap.add_argument(
        "--idnet",
        type=Path,
        default=None,
        help="also try the pipeline's identity-network linking with these trained weights",
    )
    ap.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    args = ap.parse_args(argv)

    from .report import write_report

    def log(msg):
        print(msg, flush=True)

    results = run(args, log)
    paths = write_report(results, args.out, plots=not args.no_plots, log=log)
    log("wrote " + ", ".join(str(p) for p in paths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
