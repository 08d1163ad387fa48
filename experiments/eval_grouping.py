"""How well the batch pass groups unenrolled people across cameras (no gallery at all).

Cameras: each YouTube Faces clip of ../shared/data/youtube_faces is cut into thirds; its first third and its last
third are two cameras (the middle third is dropped, so the two views are apart in time). All 4 people's 8 cameras
run side by side in one job, with the hamilton clip as a ninth camera (people whose identity is not labelled).
No gallery: every track with a face goes to a group.

Truth: a YouTube Faces track is the clip's person when most of its rows have their box centre inside the labelled
box of that frame; its other tracks (background faces) are each their own person. Hamilton's tracks have no labels:
they are distractors, i.e. a labelled track grouped with one of them loses precision, and pairs among them are not
scored.

Scores, over the labelled tracks: BCubed precision / recall / F and pairwise precision / recall / F, at track level
(every track counts once) and at face level (every CSV row counts once, so long tracks weigh more; pairs of rows of
one track are counted as correct pairs); the number of groups the labelled people fall into; a sweep of the grouping
threshold. The default threshold is the recogniser's gallery threshold (chosen on the photos of
../shared/data/identities by experiments/eval_recognition.py), not on these numbers.

What these cases cannot test: a person's two "cameras" are the same clip (same day, light, clothes, camera), so
this is easier than two real cameras; each person has one clip only; four labelled people is a small population;
the hamilton people have no truth.

    python experiments/eval_grouping.py [--weights DIR] [--out experiments/results/eval_grouping.json]
"""

import argparse
import json
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.identity_eval.data import load_clips  # noqa: E402
from jaxface import batch  # noqa: E402
from jaxface._shared import shared_path  # noqa: E402
from jaxface.trackstore import open_store, store_meta  # noqa: E402

MIN_QUALITIES = [0.0, 0.05, 0.1, 0.2, 0.3]
THRESHOLDS = [round(x, 2) for x in np.arange(0.20, 0.81, 0.04)]


def make_cameras(tmp: Path):
    """Frame folders of symlinks: <person>_a (first third) and <person>_b (last third). Returns
    [(folder, person, [label box per frame])]."""
    cams = []
    for clip in load_clips():
        n = len(clip.frames)
        third = n // 3
        for part, idx in (("a", range(0, third)), ("b", range(n - third, n))):
            folder = tmp / f"{clip.person}_{part}"
            folder.mkdir()
            for i in idx:
                (folder / clip.frames[i].name).symlink_to(clip.frames[i].resolve())
            cams.append((folder, clip.person, [clip.boxes[i] for i in idx]))
    return cams


def run(weights, out_dir: Path, inputs) -> dict:
    from jaxface.pipeline import FacePipeline
    from jaxface.runner import DirectorySink, run_job
    from jaxface.trackstore import attach_store

    pipe = FacePipeline(None, weights)
    sink = attach_store(pipe, DirectorySink(out_dir, checkpoint_every=100))
    t0 = time.perf_counter()
    report = run_job(pipe, [str(i) for i in inputs], sink, progress=False)
    report["wall_s"] = time.perf_counter() - t0
    return report


def truths(out_dir: Path, cams) -> dict:
    """(camera name, track id) -> truth label, or None for a distractor (hamilton)."""
    summary = json.loads((out_dir / "summary.json").read_text())
    by_path = {str(folder): (person, boxes) for folder, person, boxes in cams}
    out = {}
    for cam, info in summary["cameras"].items():
        votes = defaultdict(Counter)
        rows = (out_dir / info["csv"]).read_text().splitlines()
        if info["path"] not in by_path:
            for line in rows:
                out[(cam, int(line.split(",")[1]))] = None
            continue
        person, boxes = by_path[info["path"]]
        for line in rows:
            f = line.split(",")
            frame, tid = int(f[0]), int(f[1])
            x, y, w, h = (float(v) for v in f[2:6])
            cx, cy = x + w / 2, y + h / 2
            b = boxes[frame - 1]
            votes[tid][b[0] <= cx <= b[2] and b[1] <= cy <= b[3]] += 1
        for tid, v in votes.items():
            out[(cam, tid)] = person if v[True] > v[False] else f"other:{cam}:{tid}"
    return out


def scores(pred: dict, truth: dict, weight: dict) -> dict:
    """BCubed and pairwise P/R/F over the labelled items (truth not None); distractors count in precision only."""
    items = [k for k in pred if truth.get(k) is not None]
    members = defaultdict(list)
    for k in pred:
        members[pred[k]].append(k)
    p_num = r_num = tot = 0.0
    for i in items:
        w = weight[i]
        same_cluster = members[pred[i]]
        cw = sum(weight[j] for j in same_cluster)
        good = sum(weight[j] for j in same_cluster if truth.get(j) == truth[i])
        true_w = sum(weight[j] for j in items if truth[j] == truth[i])
        p_num += w * good / cw
        r_num += w * good / true_w
        tot += w
    bp, br = p_num / tot, r_num / tot

    def pairs(n):
        return n * (n - 1) / 2

    tp = fp = fn = 0.0
    for i_idx, i in enumerate(items):
        tp += pairs(weight[i])  # rows of one track: same truth, same group
        for j in items[i_idx + 1 :]:
            w = weight[i] * weight[j]
            same_t, same_c = truth[i] == truth[j], pred[i] == pred[j]
            tp += w * (same_t and same_c)
            fp += w * (same_c and not same_t)
            fn += w * (same_t and not same_c)
        for j in pred:
            if truth.get(j) is None and pred[j] == pred[i]:
                fp += weight[i] * weight[j]
    pp = tp / (tp + fp) if tp + fp else 1.0
    pr = tp / (tp + fn) if tp + fn else 1.0

    def f(a, b):
        return 2 * a * b / (a + b) if a + b else 0.0

    return {
        "bcubed_precision": round(bp, 4),
        "bcubed_recall": round(br, 4),
        "bcubed_f": round(f(bp, br), 4),
        "pairwise_precision": round(pp, 4),
        "pairwise_recall": round(pr, 4),
        "pairwise_f": round(f(pp, pr), 4),
    }


def people_found(pred: dict, truth: dict, people: list[str]) -> dict:
    """Per labelled person: the groups their tracks fall into, and whether one group holds all of them and
    nobody else."""
    out = {}
    for person in people:
        mine = [k for k in pred if truth.get(k) == person]
        groups = sorted({pred[k] for k in mine})
        pure = all(
            truth.get(k) == person or (truth.get(k) or "").startswith("other:")
            for k in pred
            if pred[k] in groups
        )
        others = sum(1 for k in pred if pred[k] in groups and truth.get(k) != person)
        out[person] = {
            "tracks": len(mine),
            "groups": len(groups),
            "found_as_one_group": len(groups) == 1 and others == 0,
            "other_tracks_in_their_groups": others,
            "pure": pure,
        }
    return out


def evaluate(out_dir: Path, cams) -> dict:
    truth = truths(out_dir, cams)
    db = open_store(out_dir)
    evidence = batch.load_evidence(db)
    meta = store_meta(db)
    db.close()
    summary = json.loads((out_dir / "summary.json").read_text())
    csv_tracks = batch.read_csv_tracks(out_dir, summary["cameras"])
    order = list(summary["cameras"])
    people = sorted({p for _, p, _ in cams})
    default = float(meta["group_threshold"])
    sweep = []
    ts = sorted(set(THRESHOLDS + [default]))
    grid = [(t, w, q) for q in (0.0, batch.MIN_GROUP_QUALITY) for w in (True, False) for t in ts]
    grid += [(default, True, q) for q in MIN_QUALITIES if q not in (0.0, batch.MIN_GROUP_QUALITY)]
    for t, weighted, min_q in grid:
        t0 = time.perf_counter()
        d = batch.decide(
            evidence,
            csv_tracks,
            None,
            1.0,
            t,
            order,
            min_group_quality=min_q,
            weighted_templates=weighted,
        )
        elapsed = time.perf_counter() - t0
        # a track left plain 'unknown' (no usable face) is a group of its own
        pred = {
            k: (v.identity if v.identity != batch.UNKNOWN else f"unknown:{k[0]}:{k[1]}")
            for k, v in d.items()
        }
        faces = {k: csv_tracks.rows[k] for k in pred}
        labelled = [k for k in pred if truth.get(k) is not None]
        left_unknown = [k for k in labelled if d[k].identity == batch.UNKNOWN]
        entry = {
            "threshold": t,
            "quality_weighted_templates": weighted,
            "min_group_quality": min_q,
            "track_level": scores(pred, truth, dict.fromkeys(pred, 1)),
            "face_level": scores(pred, truth, faces),
            "groups_of_labelled_tracks": len({pred[k] for k in labelled}),
            "groups_total": len(set(pred.values())),
            "people": people_found(pred, truth, people),
            "decide_s": round(elapsed, 4),
            "labelled_tracks_left_unknown": len(left_unknown),
            "labelled_faces_left_unknown": sum(faces[k] for k in left_unknown),
            "labelled_faces": sum(faces[k] for k in labelled),
        }
        entry["people_found_as_one_group"] = sum(
            v["found_as_one_group"] for v in entry["people"].values()
        )
        sweep.append(entry)
    d = batch.decide(
        evidence, csv_tracks, None, 1.0, default, order, min_group_quality=batch.MIN_GROUP_QUALITY
    )
    details = [
        {
            "camera": k[0],
            "track_id": k[1],
            "truth": truth.get(k),
            "label": d[k].identity,
            "rows": csv_tracks.rows[k],
            "first_frame": csv_tracks.first[k],
            "recognitions": len(evidence[k].steps) if k in evidence else 0,
            "best_quality": round(max(evidence[k].quality), 3) if k in evidence else None,
        }
        for k in d
    ]
    counts = Counter(
        "distractor" if v is None else ("other" if v.startswith("other:") else "person")
        for v in truth.values()
    )
    return {
        "default_threshold": default,
        "tracks": dict(counts),
        "labelled_people": people,
        "sweep": sweep,
        "tracks_at_default": details,
    }


# ---- final vs online names (the identity evaluation's footage) ---------------------------------------------------
def names_cameras(tmp: Path, clips):
    """The evaluated part of every clip (after its enrolment tenth) as a frame folder of symlinks."""
    cams = []
    for clip in clips:
        folder = tmp / f"{clip.person}_eval"
        folder.mkdir()
        for i in range(clip.eval_start, len(clip.frames)):
            (folder / clip.frames[i].name).symlink_to(clip.frames[i].resolve())
        cams.append(
            (folder, clip.person, [clip.boxes[i] for i in range(clip.eval_start, len(clip.frames))])
        )
    return cams


def names_gallery(path: Path, clips, weights):
    """Three enrolment frames per clip (the labelled face) and the largest face of every photo of identities/
    (not unknown/), as the identity evaluation enrols them."""
    from experiments.identity_eval.data import _face_in_box, read_frame
    from jaxface.detector import FaceDetector, read_image
    from jaxface.gallery import Gallery
    from jaxface.recognizer import Recognizer

    det, rec = FaceDetector(weights), Recognizer(weights)
    g = Gallery.create(path, rec.identity)
    for clip in clips:
        for i in clip.enrol_indices:
            image = read_frame(clip.frames[i])
            d = det.detect([image])[0]
            k = _face_in_box(d, clip.boxes[i])
            if k is not None:
                g.add_photo(clip.person, rec.embed_image(image, d.landmarks[k : k + 1])[0], str(i))
    root = shared_path("data", "identities")
    for person in sorted(p for p in root.iterdir() if p.is_dir() and p.name != "unknown"):
        for photo in sorted(person.iterdir()):
            try:
                image, _ = read_image(photo)
            except Exception:  # noqa: BLE001 - a photo that does not read is skipped, as enrol does
                continue
            d = det.detect([image])[0]
            if len(d) == 0:
                continue
            k = int(np.argmax((d.boxes[:, 2] - d.boxes[:, 0]) * (d.boxes[:, 3] - d.boxes[:, 1])))
            g.add_photo(person.name, rec.embed_image(image, d.landmarks[k : k + 1])[0], str(photo))
    return g


JOB_THRESHOLD = 0.44  # the gallery's default threshold (foamliu), which the job ran with


def score_names(out_dir: Path, cams, labels: dict, gallery_names: set) -> dict:
    """Per labelled frame: correct (the person's face carries their name), wrong (another gallery name), missed;
    false positives: faces outside the labelled box that carry a gallery name (e.g. a bystander named Obama)."""
    summary = json.loads((out_dir / "summary.json").read_text())
    by_path = {str(folder): (person, boxes) for folder, person, boxes in cams}
    correct = wrong = fp = frames = 0
    per_clip = {}
    for cam, info in summary["cameras"].items():
        person, boxes = by_path[info["path"]]
        c = w = f = 0
        hit = set()
        for line in (out_dir / info["csv"]).read_text().splitlines():
            fields = line.split(",")
            frame, tid = int(fields[0]), int(fields[1])
            name = labels.get((cam, tid, frame)) or labels[(cam, tid)]
            x, y, bw, bh = (float(v) for v in fields[2:6])
            cx, cy = x + bw / 2, y + bh / 2
            b = boxes[frame - 1]
            if b[0] <= cx <= b[2] and b[1] <= cy <= b[3] and frame not in hit:
                hit.add(frame)
                c += name == person
                w += name != person and name in gallery_names
            elif name in gallery_names:
                f += 1
        correct, wrong, fp, frames = correct + c, wrong + w, fp + f, frames + len(boxes)
        per_clip[person] = {"correct": c, "wrong": w, "false_positive": f, "frames": len(boxes)}
    p = correct / max(correct + wrong + fp, 1)
    r = correct / max(frames, 1)
    return {
        "precision": round(p, 4),
        "recall": round(r, 4),
        "f": round(2 * p * r / (p + r), 4) if p + r else 0.0,
        "correct": correct,
        "wrong_name": wrong,
        "false_positive": fp,
        "frames": frames,
        "per_clip": per_clip,
    }


def csv_labels(out_dir: Path) -> dict:
    """(camera, track id, frame) -> the identity the job wrote on that row (online names)."""
    summary = json.loads((out_dir / "summary.json").read_text())
    out = {}
    for cam, info in summary["cameras"].items():
        for line in (out_dir / info["csv"]).read_text().splitlines():
            f = line.split(",")
            out[(cam, int(f[1]), int(f[0]))] = f[10]
    return out


def names_eval(weights, tmp: Path, scales, thresholds) -> dict:
    from jaxface.gallery import Gallery
    from jaxface.pipeline import FacePipeline, PipelineConfig
    from jaxface.runner import DirectorySink, run_job
    from jaxface.trackstore import attach_store

    clips = load_clips()
    cams = names_cameras(tmp, clips)
    t0 = time.perf_counter()
    if (tmp / "gallery.db").is_file():
        gallery = Gallery.open(tmp / "gallery.db")
    else:
        gallery = names_gallery(tmp / "gallery.db", clips, weights)
    gallery_s = time.perf_counter() - t0
    gallery_names = {n for n, _ in gallery.people()}
    out = {
        "gallery": {
            "people": len(gallery_names),
            "photos": sum(c for _, c in gallery.people()),
            "build_s": round(gallery_s, 1),
        },
        "runs": [],
    }
    for scale in scales:
        run_dir = tmp / f"run_{scale:.3f}"
        if (run_dir / "report.json").is_file():
            report = json.loads((run_dir / "report.json").read_text())
        else:
            pipe = FacePipeline(gallery, weights, config=PipelineConfig(scale=scale))
            # online: the CSVs keep the names the job wrote row by row; the final names are decided below
            sink = attach_store(pipe, DirectorySink(run_dir, checkpoint_every=100), online=True)
            t0 = time.perf_counter()
            report = run_job(pipe, [str(c[0]) for c in cams], sink, progress=False)
            report["wall_s"] = time.perf_counter() - t0
            (run_dir / "report.json").write_text(json.dumps(report, default=str))
        wall = report["wall_s"]
        written = csv_labels(run_dir)
        db = open_store(run_dir)
        evidence = batch.load_evidence(db)
        db.close()
        summary = json.loads((run_dir / "summary.json").read_text())
        csv_tracks = batch.read_csv_tracks(run_dir, summary["cameras"])
        order = list(summary["cameras"])
        entry = {
            "scale": scale,
            "wall_s": round(wall, 1),
            "elapsed_s": report["elapsed_s"],
            "store_s": report.get("store_s"),
            "batch_pass_s": report.get("batch", {}).get("elapsed_s"),
            "thresholds": [],
        }
        for t in thresholds:
            g = Gallery.open(gallery.path)
            rows = {}
            variants = [
                ("final_quality_weighted", True, 0.0),
                ("final_unweighted", False, 0.0),
                ("final_quality_weighted_share_0.3", True, 0.3),
                ("final_quality_weighted_share_0.5", True, 0.5),
            ]
            for variant, weighted, share in variants:
                d = batch.decide(evidence, csv_tracks, g, t, float(t), order, weighted, 0.0, share)
                labels = {k: v.identity for k, v in d.items()}
                rows[variant] = score_names(run_dir, cams, labels, gallery_names)
            if t == JOB_THRESHOLD:  # the names the job wrote (at the gallery's threshold)
                rows["online_as_written"] = score_names(run_dir, cams, written, gallery_names)
            g.close()
            entry["thresholds"].append({"threshold": t, **rows})
        out["runs"].append(entry)
    gallery.close()
    return out


# ---- relabel on a long synthetic run ---------------------------------------------------------------------------
def synthetic_run(
    out: Path, hours: float, cameras: int = 4, fps: int = 25, people: int = 60, seed: int = 0
):
    """A finished run folder as the job writes it, for ``hours`` of footage per camera: two faces on screen per
    camera at any time, each track 10 s long, recognised every 5th frame (synthetic 128-d embeddings around one
    direction per person). Returns the person directions."""
    from jaxface.trackstore import SCHEMA_VERSION, STORE_FILE, create_store

    rng = np.random.default_rng(seed)
    dirs = rng.standard_normal((people, 128)).astype(np.float32)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    identity = {
        "recognizer": "mobilefacenet",
        "variant": "foamliu-112x112-128d",
        "embedding_size": 128,
        "weights_sha256": "synthetic",
    }
    out.mkdir(parents=True)
    db = create_store(
        out / STORE_FILE,
        {
            "schema_version": SCHEMA_VERSION,
            "jaxface_version": "synthetic",
            "recognizer": "mobilefacenet",
            "recognizer_identity": json.dumps(identity),
            "embedding_size": "128",
            "gallery": "",
            "threshold": "0.44",
            "group_threshold": "0.44",
        },
    )
    frames = int(hours * 3600 * fps)
    length = 10 * fps
    summary = {"status": "complete", "cameras": {}, "identities": {}, "errors": [], "run": {}}
    for c in range(cameras):
        cam = f"cam{c}"
        lines, recs = [], []
        tid = 0
        for lane in range(2):
            for start in range(lane * length // 2, frames, length):
                tid += 1
                person = int(rng.integers(people))
                for f in range(start, min(start + length, frames)):
                    lines.append(
                        (
                            f + 1,
                            f"{f + 1},{tid},{10 + 100 * lane}.00,20.00,60.00,60.00,0.9900,-1,-1,-1,unknown,-1.0000\n",
                        )
                    )
                    if (f - start) % 5 == 0:
                        e = dirs[person] + 0.08 * rng.standard_normal(128).astype(np.float32)
                        recs.append(
                            (
                                cam,
                                tid,
                                f,
                                f + 1,
                                0.99,
                                10.0,
                                20.0,
                                70.0,
                                80.0,
                                60.0,
                                None,
                                0.9,
                                0.8,
                                (e / np.linalg.norm(e)).astype("<f4").tobytes(),
                            )
                        )
        lines.sort(key=lambda x: x[0])
        (out / f"{cam}.csv").write_text("".join(line for _, line in lines))
        db.executemany(
            "INSERT INTO recognitions VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", recs
        )
        summary["cameras"][cam] = {
            "path": cam,
            "kind": "video",
            "fps": float(fps),
            "csv": f"{cam}.csv",
        }
    db.commit()
    db.close()
    (out / "summary.json").write_text(json.dumps(summary))
    return identity, dirs


def relabel_scale(tmp: Path, hours: float) -> dict:
    from jaxface.gallery import Gallery

    identity, dirs = synthetic_run(tmp / "run", hours)
    g = Gallery.create(tmp / "g.db", identity)
    for k in range(10):  # 10 of the 60 people enrolled
        g.add_photo(f"person{k}", dirs[k], f"p{k}")
    g.close()
    out = {"hours_per_camera": hours, "cameras": 4}
    for what, gallery in (("no_gallery", None), ("gallery_10_people", tmp / "g.db")):
        t0 = time.perf_counter()
        info = batch.relabel(tmp / "run", gallery, no_gallery=gallery is None)
        out[what] = {
            "wall_s": round(time.perf_counter() - t0, 2),
            **{k: info[k] for k in ("tracks", "named_tracks", "groups", "recognitions")},
        }
    out["csv_rows"] = sum(1 for c in range(4) for _ in open(tmp / "run" / f"cam{c}.csv"))
    out["store_mb"] = round((tmp / "run" / "tracks.db").stat().st_size / 2**20, 1)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default=None, help="converted weights folder")
    ap.add_argument(
        "--out",
        type=Path,
        default=Path(__file__).resolve().parent / "results" / "eval_grouping.json",
    )
    ap.add_argument("--no-hamilton", action="store_true", help="leave the hamilton camera out")
    ap.add_argument(
        "--keep",
        default=None,
        metavar="DIR",
        help="keep the cameras and the run in DIR; a later call with the same DIR evaluates that run again",
    )
    ap.add_argument(
        "--names",
        action="store_true",
        help="instead: final vs online names on the identity evaluation's footage and gallery "
        "(writes eval_grouping_names.json)",
    )
    ap.add_argument(
        "--relabel-hours",
        type=float,
        default=None,
        metavar="H",
        help="instead: time relabel on a synthetic finished run of H hours x 4 cameras "
        "(writes eval_grouping_relabel.json)",
    )
    args = ap.parse_args(argv)
    import jax

    if args.relabel_hours is not None:
        with tempfile.TemporaryDirectory() as tmp:
            result = relabel_scale(Path(tmp), args.relabel_hours)
        result = {
            "command": f"python experiments/eval_grouping.py --relabel-hours {args.relabel_hours}",
            **result,
        }
        args.out.with_name("eval_grouping_relabel.json").write_text(json.dumps(result, indent=1))
        print(json.dumps(result, indent=1))
        return 0

    if args.names:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(args.keep) if args.keep else Path(tmp)
            tmp.mkdir(parents=True, exist_ok=True)
            result = names_eval(args.weights, tmp, [1.0, 1 / 3], [0.35, JOB_THRESHOLD])
        result = {
            "command": "python experiments/eval_grouping.py --names",
            "jax": jax.__version__,
            "backend": jax.default_backend(),
            **result,
        }
        path = args.out.with_name("eval_grouping_names.json")
        path.write_text(json.dumps(result, indent=1))
        for entry in result["runs"]:
            for t in entry["thresholds"]:
                for v, r in t.items():
                    if v == "threshold":
                        continue
                    print(
                        f"scale {entry['scale']:.2f} t {t['threshold']} {v:34s} P {r['precision']:.3f} "
                        f"R {r['recall']:.3f} F {r['f']:.3f} wrong {r['wrong_name']} fp {r['false_positive']}"
                    )
        return 0

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(args.keep) if args.keep else Path(tmp)
        if not (tmp / "cams").is_dir():
            (tmp / "cams").mkdir(parents=True)
            cams = make_cameras(tmp / "cams")
        else:  # --keep DIR of an earlier call: evaluate its run again
            cams = make_cameras(Path(tempfile.mkdtemp()))
            cams = [(tmp / "cams" / c[0].name, *c[1:]) for c in cams]
        inputs = [c[0] for c in cams]
        hamilton = shared_path("data", "videos", "fr_short_hamilton_clip.mp4")
        if hamilton is not None and not args.no_hamilton:
            inputs.append(hamilton)
        if (tmp / "run" / "report.json").is_file():
            report = json.loads((tmp / "run" / "report.json").read_text())
        else:
            report = run(args.weights, tmp / "run", inputs)
            (tmp / "run" / "report.json").write_text(json.dumps(report, default=str))
        result = evaluate(tmp / "run", cams)
    default = next(
        e
        for e in result["sweep"]
        if e["threshold"] == result["default_threshold"]
        and e["quality_weighted_templates"]
        and e["min_group_quality"] == batch.MIN_GROUP_QUALITY
    )
    job = {
        k: report.get(k)
        for k in ("status", "steps", "camera_frames", "faces_embedded", "elapsed_s", "store_s")
    }
    job["wall_s"] = round(report["wall_s"], 2)
    job["batch_pass_s"] = report.get("batch", {}).get("elapsed_s")
    job["store_and_batch_fraction_of_job"] = round(
        ((report.get("store_s") or 0) + (job["batch_pass_s"] or 0)) / report["elapsed_s"], 4
    )
    out = {
        "command": "python experiments/eval_grouping.py"
        + (" --no-hamilton" if args.no_hamilton else ""),
        "cameras": [
            f"{c[1]} {'first' if str(c[0]).endswith('_a') else 'last'} third ({len(c[2])} frames)"
            for c in cams
        ]
        + (["fr_short_hamilton_clip (distractors)"] if len(inputs) > len(cams) else []),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "job": job,
        "default": default,
        **result,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(
        json.dumps(
            {"job": job, "default": {k: default[k] for k in default if k != "people"}}, indent=1
        )
    )
    for e in out["sweep"]:
        print(
            f"t={e['threshold']:.2f} w={int(e['quality_weighted_templates'])} "
            f"q>={e['min_group_quality']} track F {e['track_level']['bcubed_f']:.3f} "
            f"(P {e['track_level']['bcubed_precision']:.3f} R {e['track_level']['bcubed_recall']:.3f}) "
            f"face F {e['face_level']['bcubed_f']:.3f} pairwise F {e['track_level']['pairwise_f']:.3f}/"
            f"{e['face_level']['pairwise_f']:.3f} groups {e['groups_of_labelled_tracks']} "
            f"one-group people {e['people_found_as_one_group']}/4"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
