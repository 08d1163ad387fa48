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

Recognisers (``--recognizers``, default foamliu's ``mobilefacenet`` and InsightFace's
``mobilefacenet_insightface_y1_128d``) and scales (``--scales``, default native and 1/3: the cameras downscaled, faces
of 11-22 px) each get their own job over the same cameras; the cut of each recogniser is its gallery threshold as
chosen on the photos of identities/ (THRESHOLDS_FROM_PHOTOS). Per job: the default's scores, the separation of the
tracks (least similar same-person pair against most similar different-person pair), the threshold sweep, the
grouping variants (template mean / medoid / exemplars x linkage average / complete x quality floor) chosen on one
half of the people and reported on the other (:func:`variants`), and at native scale the names with a partial
gallery, with and without groups taking a name from the run (:func:`naming_partial`).

What these cases cannot test: a person's two "cameras" are the same clip (same day, light, clothes, camera), so
this is easier than two real cameras; each person has one clip only; four labelled people is a small population
(half of them: two, so a split can hardly tell variants apart); the hamilton people have no truth.

    python -m experiments.eval_grouping [--weights DIR] [--recognizers A,B] [--scales 1,1/3] [--keep DIR]
                                        [--out experiments/results/eval_grouping.json]
    python -m experiments.eval_grouping --names           # final vs online names, identity evaluation footage
    python -m experiments.eval_grouping --relabel-hours H # relabel time on a synthetic run
"""

import argparse
import json
import os
import tempfile
import time
from collections import Counter, defaultdict
from fractions import Fraction
from pathlib import Path
from typing import NamedTuple

import numpy as np

from experiments._common import RESULTS
from experiments.identity_eval.data import load_clips
from jaxface import batch
from jaxface._shared import shared_path
from jaxface.trackstore import open_store, store_meta

MIN_QUALITIES = [0.0, 0.05, 0.1, 0.2, 0.3]
# The grouping cut of each recogniser: its gallery threshold as experiments/eval_recognition.py chooses it on the
# photos of ../shared/data/identities (the middle of the error-free plateau, not on these clips): foamliu 0.44 (the
# library default); InsightFace's y1 0.44 (`python -m experiments.eval_recognition --variants
# mobilefacenet_insightface_y1_128d`, experiments/results/eval_grouping_recognizers_photos.json; the library's
# fallback for an uncalibrated 'insightface' variant is 0.35).
THRESHOLDS_FROM_PHOTOS = {"mobilefacenet": 0.44, "mobilefacenet_insightface_y1_128d": 0.44}
HAMILTON_PEOPLE = ("lin_manuel_miranda", "alex_lacamoire")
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


def run(
    weights, out_dir: Path, inputs, recognizer: str = "mobilefacenet", scale: float = 1.0
) -> dict:
    from jaxface.job.config import PipelineConfig
    from jaxface.job.sinks import DirectorySink
    from jaxface.pipeline import FacePipeline
    from jaxface.run import run_with_store

    pipe = FacePipeline(None, weights, recognizer=recognizer, config=PipelineConfig(scale=scale))
    sink = DirectorySink(out_dir, checkpoint_every=100)
    t0 = time.perf_counter()
    report = run_with_store(pipe, [str(i) for i in inputs], sink, progress=False)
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


def score_entry(d: dict, truth: dict, csv_tracks, people: list[str]) -> dict:
    """Scores of one labelling ``d`` ((camera, track id) -> Decision) against ``truth``."""
    # a track left plain 'unknown' (no usable face) is a group of its own
    pred = {
        k: (v.identity if v.identity != batch.UNKNOWN else f"unknown:{k[0]}:{k[1]}")
        for k, v in d.items()
    }
    faces = {k: csv_tracks.rows[k] for k in pred}
    labelled = [k for k in pred if truth.get(k) is not None]
    left_unknown = [k for k in labelled if d[k].identity == batch.UNKNOWN]
    entry = {
        "track_level": scores(pred, truth, dict.fromkeys(pred, 1)),
        "face_level": scores(pred, truth, faces),
        "groups_of_labelled_tracks": len({pred[k] for k in labelled}),
        "people": people_found(pred, truth, people),
        "labelled_tracks_left_unknown": len(left_unknown),
    }
    entry["people_found_as_one_group"] = sum(
        v["found_as_one_group"] for v in entry["people"].values()
    )
    return entry


def _brief(entry: dict) -> dict:
    """A score entry without the per-person detail (kept for the default only)."""
    return {k: v for k, v in entry.items() if k != "people"}


def split_truth(truth: dict, people: set) -> dict:
    """The truth restricted to ``people`` (and the background faces of their cameras): every other track becomes
    a distractor (it counts against precision when grouped with a kept person, its own pairs are not scored)."""
    out = {}
    for k, v in truth.items():
        if v is None:
            out[k] = None
        elif v.startswith("other:"):
            out[k] = v if k[0].rsplit("_", 1)[0] in people else None
        else:
            out[k] = v if v in people else None
    return out


# the variants of the grouping compared on a split of the people (choose on one half, report on the other)
VARIANT_TEMPLATES = batch.TEMPLATE_MODES
VARIANT_LINKAGES = batch.LINKAGES
VARIANT_FLOORS = [0.0, 0.05, 0.1, 0.2, 0.3]
DEFAULT_VARIANT = ("mean", "average", batch.MIN_GROUP_QUALITY)


class _Run(NamedTuple):
    """What the evaluations read of a kept run folder."""

    evidence: dict
    meta: dict
    summary: dict
    csv_tracks: dict
    order: list


def _load_run(out_dir: Path) -> _Run:
    """A run folder's stored evidence and meta, its summary, its CSV tracks and its camera order."""
    db = open_store(out_dir)
    evidence, meta = batch.load_evidence(db), store_meta(db)
    db.close()
    summary = json.loads((out_dir / "summary.json").read_text())
    return _Run(
        evidence,
        meta,
        summary,
        batch.read_csv_tracks(out_dir, summary["cameras"]),
        list(summary["cameras"]),
    )


def variants(out_dir: Path, cams, threshold: float) -> dict:
    """Every grouping variant (template x linkage x quality floor) at ``threshold``, scored on all people and on
    the two halves of a fixed split; on each half the best variant is chosen (track-level BCubed F; ties: the
    default, then the order of the grid) and reported on the other half next to the default."""
    truth = truths(out_dir, cams)
    evidence, _, summary, csv_tracks, order = _load_run(out_dir)
    people = sorted({p for _, p, _ in cams})
    halves = [set(people[0::2]), set(people[1::2])]
    grid = [DEFAULT_VARIANT] + [
        (t, lk, q)
        for t in VARIANT_TEMPLATES
        for lk in VARIANT_LINKAGES
        for q in VARIANT_FLOORS
        if (t, lk, q) != DEFAULT_VARIANT
    ]
    rows = []
    for t, lk, q in grid:
        d = batch.decide(
            evidence,
            csv_tracks,
            None,
            1.0,
            threshold,
            order,
            min_group_quality=q,
            template=t,
            linkage=lk,
        )
        row = {
            "template": t,
            "linkage": lk,
            "min_group_quality": q,
            "all": _brief(score_entry(d, truth, csv_tracks, people)),
        }
        for h, half in enumerate(halves):
            row[f"half{h}"] = _brief(
                score_entry(d, split_truth(truth, half), csv_tracks, sorted(half))
            )
        rows.append(row)

    def f(row, part):
        return row[part]["track_level"]["bcubed_f"]

    folds = []
    for h in (0, 1):
        choose, report = f"half{h}", f"half{1 - h}"
        best = max(range(len(rows)), key=lambda i: (f(rows[i], choose), -i))
        folds.append(
            {
                "chosen_on": sorted(halves[h]),
                "reported_on": sorted(halves[1 - h]),
                "chosen": {k: rows[best][k] for k in ("template", "linkage", "min_group_quality")},
                "chosen_f_on_choice_half": f(rows[best], choose),
                "default_f_on_choice_half": f(rows[0], choose),
                "chosen_track_f_on_report_half": f(rows[best], report),
                "default_track_f_on_report_half": f(rows[0], report),
                "chosen_face_f_on_report_half": rows[best][report]["face_level"]["bcubed_f"],
                "default_face_f_on_report_half": rows[0][report]["face_level"]["bcubed_f"],
            }
        )
    return {
        "threshold": threshold,
        "halves": [sorted(h) for h in halves],
        "grid": rows,
        "folds": folds,
    }


def evaluate(out_dir: Path, cams, default: float | None = None) -> dict:
    truth = truths(out_dir, cams)
    evidence, meta, summary, csv_tracks, order = _load_run(out_dir)
    people = sorted({p for _, p, _ in cams})
    default = float(meta["group_threshold"]) if default is None else default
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
        if not (t == default and weighted and min_q == batch.MIN_GROUP_QUALITY):
            del entry["people"]  # the per-person detail for the default only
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
        "separation": {
            f"floor_{f}": separation(evidence, truth, f) for f in (batch.MIN_GROUP_QUALITY, 0.0)
        },
        "sweep": sweep,
        "tracks_at_default": details,
    }


def separation(evidence: dict, truth: dict, floor: float = batch.MIN_GROUP_QUALITY) -> dict:
    """How far apart the recogniser puts the tracks that grouping sees (best face quality >= ``floor``), by the
    cosine of their mean templates: the least similar pair of one labelled person's tracks (genuine) against the
    most similar pair of a labelled track and any track of someone else, hamilton's included (impostor). A cut
    between the two separates everyone; the gap is the room a threshold has."""
    keys = [k for k in evidence if max(evidence[k].quality) >= floor and k in truth]
    sim = batch.track_similarity([evidence[k] for k in keys])
    genuine, impostor = [], []
    for i, a in enumerate(keys):
        for j in range(i + 1, len(keys)):
            b = keys[j]
            ta, tb = truth[a], truth[b]
            if ta is None and tb is None:
                continue  # hamilton among itself: no truth
            (genuine if ta == tb else impostor).append(float(sim[i, j]))
    lo = min(genuine) if genuine else None
    hi = max(impostor) if impostor else None
    return {
        "tracks": len(keys),
        "genuine_pairs": len(genuine),
        "impostor_pairs": len(impostor),
        "least_similar_genuine": None if lo is None else round(lo, 4),
        "most_similar_impostor": None if hi is None else round(hi, 4),
        "gap": None if lo is None or hi is None else round(lo - hi, 4),
    }


# ---- groups taking a name from the run, with a partial gallery ------------------------------------------------
def naming_partial(
    out_dir: Path, cams, gallery_path: Path, tmp: Path, group_threshold: float
) -> dict:
    """The grouping cases named against a partial gallery (:func:`build_partial_gallery`: frames of the middle
    third of each clip, which no camera shows, and hamilton's two people): for each half of the people, a copy of
    it without the other half's people, the final names decided from the run's store with and without groups
    taking names from the run (grouping cut ``group_threshold``, the default quality floor). Per track and per
    CSV row of the labelled tracks: correct (an enrolled person's track named as that person), wrong (a gallery
    name that is not the track's person, on any labelled track: the left-out people's and the background faces'
    included), ``left_out_named`` (a left-out person's track given any gallery name: must stay 0),
    ``background_named`` (a background face of a YouTube clip given a gallery name); P = correct / (correct +
    wrong), R = correct / the enrolled people's tracks. Hamilton's tracks have no truth: how many got a name
    (and how many of those from the run) is counted on its own."""
    import shutil

    from jaxface.gallery import Gallery

    truth = truths(out_dir, cams)
    evidence, _, summary, csv_tracks, order = _load_run(out_dir)
    people = sorted({p for _, p, _ in cams})
    out = []
    for h, half in enumerate([set(people[0::2]), set(people[1::2])]):
        path = tmp / f"partial_gallery_{h}.db"
        shutil.copy(gallery_path, path)
        g = Gallery.open(path)
        for person in people:
            if person not in half:
                g.remove_person(person)
        entry = {"enrolled": sorted(half), "left_out": sorted(set(people) - half)}
        for variant, name_groups in (("final_default", False), ("final_groups_named", True)):
            d = batch.decide(
                evidence,
                csv_tracks,
                g,
                g.threshold,
                group_threshold,
                order,
                min_group_quality=batch.MIN_GROUP_QUALITY,
                name_groups=name_groups,
            )
            gallery_names = {n for n, _ in g.people()}
            counts = Counter()
            for k, v in d.items():
                t = truth.get(k)
                rows = csv_tracks.rows[k]
                named = v.identity in gallery_names
                if t is None:
                    counts["hamilton_tracks_named"] += named
                    counts["hamilton_tracks_named_from_run"] += v.named_from_run
                    continue
                for level, w in (("tracks", 1), ("rows", rows)):
                    if t in half:
                        counts[f"enrolled_{level}"] += w
                        counts[f"correct_{level}"] += w * (v.identity == t)
                    if named and v.identity != t:
                        counts[f"wrong_{level}"] += w
                    if named and t in people and t not in half:
                        counts[f"left_out_named_{level}"] += w
                    if named and t.startswith("other:"):
                        counts[f"background_named_{level}"] += w
                    counts[f"named_from_run_{level}"] += w * v.named_from_run
            r = dict(counts)
            for level in ("tracks", "rows"):
                c, w, n = (counts[f"{x}_{level}"] for x in ("correct", "wrong", "enrolled"))
                p, rc = c / max(c + w, 1), c / max(n, 1)
                r[f"precision_{level}"] = round(p, 4)
                r[f"recall_{level}"] = round(rc, 4)
                r[f"f_{level}"] = round(2 * p * rc / (p + rc), 4) if p + rc else 0.0
            entry[variant] = r
        g.close()
        out.append(entry)
    return {"gallery": str(gallery_path.name), "halves": out}


# ---- final vs online names (the identity evaluation's footage) ---------------------------------------------------
def names_cameras(tmp: Path, clips):
    """The evaluated part of every clip (after its enrolment tenth) as a frame folder of symlinks."""
    cams = []
    for clip in clips:
        folder = tmp / f"{clip.person}_eval"
        kept = folder.is_dir()  # --keep DIR of an earlier call
        folder.mkdir(exist_ok=True)
        for i in range(clip.eval_start, len(clip.frames)):
            if not kept:
                (folder / clip.frames[i].name).symlink_to(clip.frames[i].resolve())
        cams.append(
            (folder, clip.person, [clip.boxes[i] for i in range(clip.eval_start, len(clip.frames))])
        )
    return cams


def names_gallery(path: Path, clips, weights):
    """Three enrolment frames per clip (the labelled face) and the largest face of every photo of identities/
    (not unknown/), as the identity evaluation enrols them."""
    from experiments.identity_eval.data import _face_in_box, read_frame
    from jaxface.detector import FaceDetector
    from jaxface.gallery import Gallery
    from jaxface.images import read_image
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
    from jaxface.job.config import PipelineConfig
    from jaxface.job.sinks import DirectorySink
    from jaxface.pipeline import FacePipeline
    from jaxface.run import run_with_store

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
            sink = DirectorySink(run_dir, checkpoint_every=100)
            t0 = time.perf_counter()
            report = run_with_store(
                pipe, [str(c[0]) for c in cams], sink, online=True, progress=False
            )
            report["wall_s"] = time.perf_counter() - t0
            (run_dir / "report.json").write_text(json.dumps(report, default=str))
        wall = report["wall_s"]
        written = csv_labels(run_dir)
        evidence, _, summary, csv_tracks, order = _load_run(run_dir)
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
            # what the batch pass does (grouping cut and quality floor as finalize), without and with groups
            # taking the name of a person named elsewhere in the run
            # (and, to see what the quality floor does for it, both again with every track grouped)
            for variant, name_groups, floor in (
                ("final_default", False, batch.MIN_GROUP_QUALITY),
                ("final_groups_named", True, batch.MIN_GROUP_QUALITY),
                ("final_floor_0", False, 0.0),
                ("final_groups_named_floor_0", True, 0.0),
            ):
                d = batch.decide(
                    evidence,
                    csv_tracks,
                    g,
                    t,
                    batch.default_group_threshold("foamliu"),
                    order,
                    min_group_quality=floor,
                    name_groups=name_groups,
                )
                labels = {k: v.identity for k, v in d.items()}
                rows[variant] = score_names(run_dir, cams, labels, gallery_names)
                rows[variant]["tracks_named_from_run"] = sum(v.named_from_run for v in d.values())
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


# ---- people seen in several recordings (issue 24) -----------------------------------------------------------------
# Cameras where one person is seen in several recordings: each enrolled person's photo folder of
# ../shared/data/identities as one camera (every photo letterboxed into CANVAS, shown PHOTO_REPEAT frames, then
# PHOTO_GAP black frames, so each photo is its own short track: photos of one person taken on different days), the
# 14 single photos of identities/unknown/ as one camera of strangers (each their own person), and every YouTube Faces
# clip cut into quarters played as four cameras with another look each (MULTI_LOOKS: as filmed, dark, small and
# heavily compressed, bright and soft). The hamilton clip is a camera of distractors; its two people's photos
# (HAMILTON_PEOPLE) are left out, since their hamilton tracks carry no truth.
CANVAS = (480, 640)  # height, width
PHOTO_REPEAT = 4
PHOTO_GAP = 2
MULTI_LOOKS = ("plain", "dark", "small_jpeg", "bright_soft")


def _look(image: np.ndarray, look: str) -> np.ndarray:
    import cv2

    if look == "dark":  # under-exposed: x0.45, then gamma 1.3
        x = (image.astype(np.float32) / 255.0 * 0.45) ** 1.3
        return np.clip(x * 255.0, 0, 255).astype(np.uint8)
    if (
        look == "small_jpeg"
    ):  # a lower-resolution camera (0.6x) that compresses hard (JPEG quality 15)
        small = cv2.resize(image, None, fx=0.6, fy=0.6, interpolation=cv2.INTER_AREA)
        ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 15])
        return cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if look == "bright_soft":  # over-exposed, low contrast, out of focus
        x = image.astype(np.float32) * 0.6 + 110.0
        return cv2.GaussianBlur(np.clip(x, 0, 255).astype(np.uint8), (5, 5), 1.5)
    return image


def _letterbox(image: np.ndarray) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    s = min(1.0, CANVAS[1] / w, CANVAS[0] / h)
    if s < 1.0:
        image = cv2.resize(image, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    h, w = image.shape[:2]
    out = np.zeros((*CANVAS, 3), np.uint8)
    y, x = (CANVAS[0] - h) // 2, (CANVAS[1] - w) // 2
    out[y : y + h, x : x + w] = image
    return out


def make_multi_cameras(tmp: Path) -> list[dict]:
    """Write the cameras (frame folders) under ``tmp``. Returns one dict per camera: folder, kind ('photos' or
    'clip'), the person ('' for the strangers), and per frame the photo's truth label or None (photos) / the
    labelled box (clips, in the camera's pixels)."""
    import cv2

    from jaxface.images import read_image

    cams = []
    root = shared_path("data", "identities")
    people = sorted(p for p in root.iterdir() if p.is_dir() and p.name not in HAMILTON_PEOPLE)
    for person in people:
        stranger = person.name == "unknown"
        folder = tmp / ("strangers_photos" if stranger else f"{person.name}_photos")
        folder.mkdir()
        labels, n = [], 0
        for photo in sorted(person.iterdir()):
            try:
                image, _ = read_image(photo)
            except Exception:  # noqa: BLE001 - a photo that does not read is left out
                continue
            frame = _letterbox(np.ascontiguousarray(image[..., :3]))
            label = f"stranger:{photo.stem}" if stranger else person.name
            for k in range(PHOTO_REPEAT + PHOTO_GAP):
                n += 1
                img = frame if k < PHOTO_REPEAT else np.zeros_like(frame)
                cv2.imwrite(str(folder / f"{n:05d}.png"), img)
                labels.append(label if k < PHOTO_REPEAT else None)
        cams.append(
            {
                "folder": folder,
                "kind": "photos",
                "person": "" if stranger else person.name,
                "frames": labels,
            }
        )
    for clip in load_clips():
        n = len(clip.frames)
        q = n // len(MULTI_LOOKS)
        for part, look in enumerate(MULTI_LOOKS):
            folder = tmp / f"{clip.person}_{look}"
            folder.mkdir()
            scale = 0.6 if look == "small_jpeg" else 1.0
            boxes = []
            for i in range(part * q, (part + 1) * q):
                img = _look(cv2.imread(str(clip.frames[i])), look)
                cv2.imwrite(str(folder / f"{i + 1:05d}.png"), img)
                boxes.append([float(v) * scale for v in clip.boxes[i]])
            cams.append({"folder": folder, "kind": "clip", "person": clip.person, "frames": boxes})
    return cams


def multi_truths(out_dir: Path, cams: list[dict]) -> dict:
    """(camera, track id) -> truth: the person, ``stranger:<photo>``, ``other:<camera>:<id>`` (a background face:
    not the largest face of its photo, or outside a clip's labelled box) or None (hamilton: no truth)."""
    summary = json.loads((out_dir / "summary.json").read_text())
    by_path = {str(c["folder"]): c for c in cams}
    out = {}
    for cam, info in summary["cameras"].items():
        rows = [line.split(",") for line in (out_dir / info["csv"]).read_text().splitlines()]
        c = by_path.get(info["path"])
        if c is None:
            for f in rows:
                out[(cam, int(f[1]))] = None
            continue
        votes = defaultdict(Counter)
        if c["kind"] == "photos":
            largest = {}
            for f in rows:
                area = float(f[4]) * float(f[5])
                if area > largest.get(int(f[0]), (0.0, None))[0]:
                    largest[int(f[0])] = (area, int(f[1]))
            for f in rows:
                frame, tid = int(f[0]), int(f[1])
                label = c["frames"][frame - 1]
                votes[tid][label if label is not None and largest[frame][1] == tid else None] += 1
        else:
            for f in rows:
                frame, tid = int(f[0]), int(f[1])
                x, y, w, h = (float(v) for v in f[2:6])
                b = c["frames"][frame - 1]
                inside = b[0] <= x + w / 2 <= b[2] and b[1] <= y + h / 2 <= b[3]
                votes[tid][c["person"] if inside else None] += 1
        for tid, v in votes.items():
            label, count = v.most_common(1)[0]
            out[(cam, tid)] = (
                label if label is not None and count * 2 > sum(v.values()) else f"other:{cam}:{tid}"
            )
    return out


def multi_run_dir(tmp: Path, rec: str) -> Path:
    return tmp / f"multi_run_{rec}"


def multi_job(weights, tmp: Path, rec: str = "mobilefacenet", hamilton: bool = True):
    """The cameras and one job over all of them (both reused from ``tmp`` when there)."""
    cams_dir = tmp / "multi_cams"
    spec = tmp / "multi_cams.json"
    if spec.is_file():
        cams = json.loads(spec.read_text())
        for c in cams:
            c["folder"] = Path(c["folder"])
    else:
        if cams_dir.exists():
            import shutil

            shutil.rmtree(cams_dir)
        cams_dir.mkdir(parents=True)
        cams = make_multi_cameras(cams_dir)
        spec.write_text(json.dumps([{**c, "folder": str(c["folder"])} for c in cams]))
    inputs = [c["folder"] for c in cams]
    ham = shared_path("data", "videos", "fr_short_hamilton_clip.mp4")
    if hamilton and ham is not None:
        inputs.append(ham)
    run_dir = multi_run_dir(tmp, rec)
    if (run_dir / "report.json").is_file():
        report = json.loads((run_dir / "report.json").read_text())
    else:
        report = run(weights, run_dir, inputs, rec)
        (run_dir / "report.json").write_text(json.dumps(report, default=str))
    return cams, run_dir, report


def merges_of_people(pred: dict, truth: dict) -> int:
    """How many times two people share a group: per group, the number of distinct people in it minus one, over the
    tracks with a truth (the hamilton tracks, without truth, count as one more person when they share a group with
    a labelled track; among themselves they are not scored)."""
    groups = defaultdict(set)
    for k, g in pred.items():
        groups[g].add(truth.get(k) or "distractor")
    return sum(max(0, len(p) - 1) for p in groups.values() if p != {"distractor"})


def multi_split(truth: dict, people: set) -> dict:
    """The truth of ``people`` only: every other track (other people, strangers, background faces) is a
    distractor (it counts against precision when grouped with a kept person)."""
    return {k: (v if v in people else None) for k, v in truth.items()}


def grouping_variants() -> dict:
    """The grouping variants compared on the evaluation: name -> decide() keyword arguments (in the order that
    breaks ties when choosing: the grouping before first, then the stricter settings). Besides decide()'s own
    arguments a variant may hold the experiment's hooks (:func:`_apply_variant`): ``cut`` (another grouping cut),
    ``image_quality`` ((contrast, sharpness) of :func:`image_quality_factor`), ``contrast_floor`` (a track whose
    thumbnails all have a lower contrast has no usable face), ``similarity`` (a function
    (tracks, similarity) -> similarity) and ``cluster`` (HDBSCAN's settings, :func:`hdbscan_cluster`; only when
    scikit-learn is installed)."""
    from jaxface.batch.grouping import GroupingRule

    before = GroupingRule(weak_evidence=0.0)
    out = {"average (before)": {"grouping": before}}
    out["average, unweighted templates"] = {"grouping": before, "weighted_templates": False}
    out["exemplar similarity, average"] = {"template": "exemplars"}
    out["medoid, average"] = {"template": "medoid"}
    for w in (0.5, 1.0, 2.0):
        for m in (0.2, 0.15, 0.1):
            out[f"weak < {w} held out (strong +{m})"] = {
                "grouping": GroupingRule(weak_evidence=w, strong_margin=m)
            }
    for lm in (0.15, 0.1, 0.06, 0.03, 0.0):
        for fl in (0.3, 0.25, 0.2):
            out[f"linked +{lm} floor {fl}"] = {
                "grouping": GroupingRule(weak_evidence=0.0, link_margin=lm, link_floor=fl)
            }
            for w in (0.5, 1.0):
                out[f"linked +{lm} floor {fl}, weak < {w} (strong +0.2)"] = {
                    "grouping": GroupingRule(
                        weak_evidence=w, strong_margin=0.2, link_margin=lm, link_floor=fl
                    )
                }
    # several templates per track: the mean of its k best faces, or the best of p sub-means (its faces in p runs of
    # steps), each track pair compared by its most similar pair of sub-means (max of means)
    for k in (1, 3, 5):
        out[f"{k} best faces' mean as template"] = {"similarity": _best_k_similarity(k)}
    for p in (2, 3):
        for cut in (0.44, 0.5, 0.56):
            out[f"max of {p} sub-means, cut {cut}"] = {
                "similarity": _sub_means_similarity(p),
                "cut": cut,
            }
    # the run's own tracks as a cohort: each track's mean similarity to the others taken out (centring), or the
    # run's first principal directions of the templates removed (what poor faces share)
    for cut in (0.44, 0.48):
        out[f"run-centred similarity, cut {cut}"] = {"similarity": _centred_similarity, "cut": cut}
    for k in (1, 2):
        for cut in (0.4, 0.5):
            out[f"{k} principal directions removed, cut {cut}"] = {
                "similarity": _principal_removed_similarity(k),
                "cut": cut,
            }
    # a face quality that sees contrast and blur: each track's qualities times its best thumbnail's factor
    for c0 in (20.0, 30.0, 40.0):
        for r0 in (0.0, 0.15, 0.2):
            name = f"image quality: contrast / {c0:g}" + (f" x sharpness / {r0:g}" if r0 else "")
            out[name] = {"image_quality": (c0, r0)}
            out[name + ", weak < 1"] = {
                "image_quality": (c0, r0),
                "grouping": GroupingRule(weak_evidence=1.0),
            }
    # a floor on contrast instead: a track whose thumbnails' faces all have a grey-level standard deviation under C
    # (nearly uniform: a face in the dark) has no usable face, as one under the quality floor
    for c in (5.0, 10.0, 15.0, 20.0):
        out[f"thumbnail contrast floor {c:g}"] = {"contrast_floor": c}
    if _have_sklearn():
        for mcs in (2, 3):
            for ms in (1, 2, 3):
                for eps in (0.0, 0.3, 0.56):
                    out[f"HDBSCAN min_cluster_size {mcs} min_samples {ms} epsilon {eps}"] = {
                        "cluster": {
                            "min_cluster_size": mcs,
                            "min_samples": ms,
                            "cluster_selection_epsilon": eps,
                        }
                    }
    out["default (GroupingRule())"] = {"grouping": GroupingRule()}
    return out


def _have_sklearn() -> bool:
    try:
        import sklearn.cluster  # noqa: F401 - optional: only this experiment's HDBSCAN variants use it
    except ImportError:
        return False
    return True


def _hdbscan_note() -> str:
    if not _have_sklearn():
        return (
            "not measured: scikit-learn is not installed (HDBSCAN is sklearn.cluster.HDBSCAN; "
            "pip install scikit-learn, an optional extra of this experiment only)"
        )
    import sklearn

    return f"sklearn.cluster.HDBSCAN of scikit-learn {sklearn.__version__}"


def _best_k_similarity(k: int):
    def similarity(tracks, _sim):
        t = []
        for e in tracks:
            emb, q = e.unit_embeddings(), np.asarray(e.quality, np.float64)
            order = np.argsort(-q, kind="stable")[:k]
            w = q[order] if q[order].sum() > 0 else np.ones(len(order))
            m = (w[:, None] * emb[order]).sum(0)
            t.append(m / max(np.linalg.norm(m), 1e-12))
        t = np.stack(t)
        return t @ t.T

    return similarity


def _sub_means_similarity(parts: int):
    def similarity(tracks, _sim):
        subs = []
        for e in tracks:
            emb, q = e.unit_embeddings(), np.asarray(e.quality, np.float64) + 1e-9
            rows = []
            for chunk in np.array_split(np.arange(len(emb)), min(parts, len(emb))):
                m = (q[chunk, None] * emb[chunk]).sum(0)
                rows.append(m / max(np.linalg.norm(m), 1e-12))
            subs.append(np.stack(rows))
        n = len(subs)
        out = np.ones((n, n))
        for i in range(n):
            for j in range(i + 1, n):
                out[i, j] = out[j, i] = float((subs[i] @ subs[j].T).max())
        return out

    return similarity


def _centred_similarity(tracks, sim):
    sim = np.asarray(sim, np.float64)
    if len(sim) < 3:
        return sim
    m = sim.copy()
    np.fill_diagonal(m, np.nan)
    mu = np.nanmean(m, 1)
    return sim - 0.5 * (mu[:, None] + mu[None, :]) + float(np.nanmean(mu))


def _principal_removed_similarity(k: int):
    def similarity(tracks, sim):
        t = np.stack([e.template() for e in tracks])
        if len(t) < 10:
            return sim
        x = t - t.mean(0)
        p = np.linalg.svd(x, full_matrices=False)[2][:k]
        y = x - (x @ p.T) @ p
        y /= np.maximum(np.linalg.norm(y, axis=1, keepdims=True), 1e-12)
        return y @ y.T

    return similarity


def thumbnail_contrast_sharpness(jpeg: bytes) -> tuple[float, float] | None:
    """(contrast, sharpness) of a stored thumbnail's face (its central 80 x 80 of 112 x 112, as
    batch.thumbnail_exposure reads it): the standard deviation of its grey levels, and the standard deviation of
    its Laplacian over that contrast (blur lowers it, whatever the exposure); None when it does not decode."""
    import cv2

    grey = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    if grey is None or grey.size == 0:
        return None
    h, w = grey.shape
    face = grey[round(h / 7) : h - round(h / 7), round(w / 7) : w - round(w / 7)].astype(np.float32)
    sd = float(face.std())
    lap = float(np.sqrt(cv2.Laplacian(face, cv2.CV_32F).var()))
    return sd, lap / max(sd, 1e-6)


def image_quality_factor(stats: list, contrast: float, sharpness: float) -> float:
    """A track's image-quality factor in [0, 1] from its thumbnails' (contrast, sharpness): the best thumbnail's
    min(1, contrast / ``contrast``) x min(1, sharpness / ``sharpness``) (``sharpness`` 0: contrast only); 1 when
    the track has no thumbnail (unknown)."""
    if not stats:
        return 1.0
    return max(
        min(1.0, c / contrast) * (min(1.0, s / sharpness) if sharpness else 1.0) for c, s in stats
    )


def thumbnail_stats(run_dir: Path) -> dict:
    """(camera, track id) -> [(contrast, sharpness)] of its stored thumbnails."""
    db = open_store(run_dir)
    out = defaultdict(list)
    for cam, tid, jpeg in db.execute("SELECT camera, track_id, jpeg FROM thumbnails"):
        cs = thumbnail_contrast_sharpness(jpeg)
        if cs is not None:
            out[(cam, int(tid))].append(cs)
    db.close()
    return dict(out)


def hdbscan_cluster(settings: dict):
    """A stand-in for batch.naming.cluster_tracks: scikit-learn's HDBSCAN on the tracks' cosine distance
    (precomputed), a cannot-link pair at the largest distance (2); every noise track is a group of its own.
    HDBSCAN has no cut: the grouping cut is not used. Cannot-link is not guaranteed (density may chain two tracks
    seen together into one cluster); the merges count what that costs."""
    from sklearn.cluster import HDBSCAN

    from jaxface.batch.grouping import cluster_tracks

    def cluster(
        tracks, cannot_link, threshold, rule=None, similarity=None, weighted_templates=True
    ):
        sim = np.asarray(similarity, np.float64)
        if len(sim) < 3:
            return cluster_tracks(tracks, cannot_link, threshold, rule, similarity)
        dist = np.clip(1.0 - sim, 0.0, 2.0)
        for i, j in cannot_link:
            dist[i, j] = dist[j, i] = 2.0
        np.fill_diagonal(dist, 0.0)
        labels = HDBSCAN(metric="precomputed", copy=True, **settings).fit(dist).labels_.copy()
        top = int(labels.max()) + 1
        for i in np.flatnonzero(labels < 0):
            labels[i] = top
            top += 1
        return np.unique(labels, return_inverse=True)[1].astype(np.int64), {}

    return cluster


def _apply_variant(kwargs: dict, evidence: dict, run_dir: Path | None, threshold: float, stats):
    """decide()'s arguments, evidence, cut and patches of one variant (its experiment hooks applied)."""
    import copy
    import unittest.mock

    from jaxface.batch import naming

    kwargs = dict(kwargs)
    cut = kwargs.pop("cut", threshold)
    patches = []
    iq = kwargs.pop("image_quality", None)
    if iq is not None:
        scaled = {}
        for k, e in evidence.items():
            f = image_quality_factor(stats.get(k, []), *iq)
            e2 = copy.copy(e)
            e2.quality = [q * f for q in e.quality]
            scaled[k] = e2
        evidence = scaled
    floor = kwargs.pop("contrast_floor", None)
    if floor is not None:
        kept = {}
        for k, e in evidence.items():
            e2 = copy.copy(e)
            if stats.get(k) and max(c for c, _ in stats[k]) < floor:
                e2.quality = [0.0] * len(e.quality)
            kept[k] = e2
        evidence = kept
    fn = kwargs.pop("similarity", None)
    if fn is not None:
        plain = naming.track_similarity
        patches.append(
            unittest.mock.patch.object(
                naming,
                "track_similarity",
                lambda tracks, *a, **k: fn(tracks, plain(tracks, *a, **k)),
            )
        )
    settings = kwargs.pop("cluster", None)
    if settings is not None:
        patches.append(
            unittest.mock.patch.object(naming, "cluster_tracks", hdbscan_cluster(settings))
        )
    return kwargs, evidence, cut, patches


def score_variants(
    evidence, csv_tracks, order, truth, parts: dict, threshold: float, run_dir: Path | None = None
) -> list[dict]:
    """Every variant of :func:`grouping_variants` scored on each part (name -> (truth, people)); ``run_dir``:
    the run folder (for the thumbnails the image-quality variants read)."""
    import contextlib

    rows = []
    stats = thumbnail_stats(run_dir) if run_dir is not None else {}
    for name, variant in grouping_variants().items():
        kwargs, ev, cut, patches = _apply_variant(variant, evidence, run_dir, threshold, stats)
        t0 = time.perf_counter()
        try:
            with contextlib.ExitStack() as stack:
                for p in patches:
                    stack.enter_context(p)
                d = batch.decide(
                    ev,
                    csv_tracks,
                    None,
                    1.0,
                    cut,
                    order,
                    min_group_quality=batch.MIN_GROUP_QUALITY,
                    **kwargs,
                )
        except (
            TypeError,
            ValueError,
        ) as exc:  # scikit-learn 1.9.1's HDBSCAN fails on some epsilons
            rows.append({"variant": name, "error": f"{type(exc).__name__}: {exc}"})
            continue
        row = {"variant": name, "decide_s": round(time.perf_counter() - t0, 4)}
        if cut != threshold:
            row["cut"] = cut
        pred = {
            k: (v.identity if v.identity != batch.UNKNOWN else f"unknown:{k[0]}:{k[1]}")
            for k, v in d.items()
        }
        for part, (t, people) in parts.items():
            e = _brief(score_entry(d, t, csv_tracks, people))
            e["merges_of_two_people"] = merges_of_people(pred, truth if part == "all" else t)
            row[part] = e
        rows.append(row)
    return rows


def choose(rows: list[dict], on: str, todays: dict | None = None) -> dict:
    """The variant chosen on part ``on``: fewest merges of two people there, then fewest on today's cases
    (``todays``: variant -> its scores there), then no regression there (tracks and faces BCubed F at least the
    grouping before's, rows[0]: the issue's no-regression rule), then the highest face-level BCubed F, then
    track-level F; ties: the earlier variant. A variant that failed (an ``error`` row) is never chosen."""
    todays = todays or {}
    before = todays.get(rows[0]["variant"], {})

    def regressed(name):
        t = todays.get(name)
        if not t or not before:
            return False
        return any(
            t[level]["bcubed_f"] < before[level]["bcubed_f"]
            for level in ("track_level", "face_level")
        )

    return max(
        ((i, r) for i, r in enumerate(rows) if "error" not in r),
        key=lambda ir: (
            -ir[1][on]["merges_of_two_people"],
            -todays.get(ir[1]["variant"], {}).get("merges_of_two_people", 0),
            not regressed(ir[1]["variant"]),
            ir[1][on]["face_level"]["bcubed_f"],
            ir[1][on]["track_level"]["bcubed_f"],
            -ir[0],
        ),
    )[1]


def evaluate_multi(weights, tmp: Path, rec: str, base_dirs: list | None = None) -> dict:
    """The people seen in several recordings: the job, the variants on all people and on each half, a variant
    chosen on one half and reported on the other; and the same variants on today's cases (``base_dirs``: run
    folders of :func:`evaluate_recognizer`, with their cameras) for regressions."""
    cams, run_dir, report = multi_job(weights, tmp, rec)
    truth = multi_truths(run_dir, cams)
    evidence, _, summary, csv_tracks, order = _load_run(run_dir)
    people = sorted({v for v in truth.values() if v and ":" not in v})
    halves = [set(people[0::2]), set(people[1::2])]
    scored = multi_split(truth, set(people))
    parts = {"all": (scored, people)}
    for h, half in enumerate(halves):
        parts[f"half{h}"] = (multi_split(truth, half), sorted(half))
    cut = THRESHOLDS_FROM_PHOTOS.get(rec, float(store_meta(open_store(run_dir))["group_threshold"]))
    rows = score_variants(evidence, csv_tracks, order, truth, parts, cut, run_dir)
    counts = Counter(
        "hamilton (no truth)"
        if v is None
        else v.split(":")[0]
        if ":" in v
        else "person seen in several recordings"
        for v in truth.values()
    )
    out = {
        "recognizer": rec,
        "cut": cut,
        "job": {k: report.get(k) for k in ("status", "camera_frames", "faces_embedded", "wall_s")},
        "tracks": dict(counts),
        "people": people,
        "halves": [sorted(h) for h in halves],
        "hdbscan": _hdbscan_note(),
        "variants": rows,
    }
    base = []
    for bdir, bcams in base_dirs or []:
        bt = truths(bdir, bcams)
        b = _load_run(bdir)
        bpeople = sorted({p for _, p, _ in bcams})
        brows = score_variants(
            b.evidence, b.csv_tracks, b.order, bt, {"all": (bt, bpeople)}, cut, bdir
        )
        base.append({"run": bdir.name, "variants": brows})
    out["todays_cases"] = base
    todays = {r["variant"]: r["all"] for b in base for r in b["variants"] if "error" not in r}
    folds = []
    for h in (0, 1):
        c = choose(rows, f"half{h}", todays)
        rep = f"half{1 - h}"
        before = rows[0]
        folds.append(
            {
                "chosen_on": sorted(halves[h]),
                "reported_on": sorted(halves[1 - h]),
                "chosen": c["variant"],
                "chosen_on_report_half": c[rep],
                "before_on_report_half": before[rep],
            }
        )
    out["folds"] = folds
    return out


def print_multi(out: dict) -> None:
    print(
        f"\n== people seen in several recordings, {out['recognizer']}, cut {out['cut']}: {out['tracks']}"
    )
    print(f"HDBSCAN: {out['hdbscan']}")
    base = {
        r["variant"]: r["all"]
        for b in out["todays_cases"]
        for r in b["variants"]
        if "error" not in r
    }
    print(
        "variant: all people faces F (P/R) tracks F, merges | half0 faces F, merges | half1 faces F, merges"
        " | today's cases tracks F / faces F, merges"
    )
    for r in out["variants"]:
        if "error" in r:
            print(f"  {r['variant'][:52]:52s} {r['error']}")
            continue
        a, h0, h1 = r["all"], r["half0"], r["half1"]
        b = base.get(r["variant"])
        bs = (
            f"{b['track_level']['bcubed_f']:.3f} / {b['face_level']['bcubed_f']:.3f}, "
            f"{b['merges_of_two_people']}"
            if b
            else "-"
        )
        print(
            f"  {r['variant'][:52]:52s} {a['face_level']['bcubed_f']:.3f} ({a['face_level']['bcubed_precision']:.3f}/"
            f"{a['face_level']['bcubed_recall']:.3f}) {a['track_level']['bcubed_f']:.3f}, {a['merges_of_two_people']}"
            f" | {h0['face_level']['bcubed_f']:.3f}, {h0['merges_of_two_people']} | "
            f"{h1['face_level']['bcubed_f']:.3f}, {h1['merges_of_two_people']} | {bs}"
        )
    for f in out["folds"]:
        c, b = f["chosen_on_report_half"], f["before_on_report_half"]
        print(
            f"  chosen on half {f['chosen_on']}: {f['chosen']!r} -> on the other half faces F "
            f"{c['face_level']['bcubed_f']:.3f} (P {c['face_level']['bcubed_precision']:.3f}), tracks F "
            f"{c['track_level']['bcubed_f']:.3f}, merges {c['merges_of_two_people']}; before: faces F "
            f"{b['face_level']['bcubed_f']:.3f} (P {b['face_level']['bcubed_precision']:.3f}), tracks F "
            f"{b['track_level']['bcubed_f']:.3f}, merges {b['merges_of_two_people']}"
        )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default=None, help="converted weights folder")
    ap.add_argument(
        "--out",
        type=Path,
        default=RESULTS / "eval_grouping.json",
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
    ap.add_argument(
        "--recognizers",
        default="mobilefacenet,mobilefacenet_insightface_y1_128d",
        help="comma-separated converted recognisers to compare (default: foamliu and InsightFace's y1)",
    )
    ap.add_argument(
        "--scales", default="1,1/3", help="comma-separated camera scales (default: native and 1/3)"
    )
    ap.add_argument(
        "--multi",
        action="store_true",
        help="instead: the people seen in several recordings (writes eval_grouping_multi.json); with --keep DIR "
        "today's cases are scored too when DIR holds their runs",
    )
    args = ap.parse_args(argv)
    import jax

    if args.multi:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(args.keep) if args.keep else Path(tmp)
            tmp.mkdir(parents=True, exist_ok=True)
            # today's cases kept by an earlier call (eval_grouping --keep DIR2): DIR/run_<recogniser>, a folder
            # or a link to DIR2/run_<recogniser>, scored with the cameras next to it (DIR2/cams)
            plan = None
            results = []
            for rec in [r for r in args.recognizers.split(",") if r]:
                if not _converted(args.weights, rec):
                    print(
                        f"note: recogniser {rec!r} is not converted in the weights folder; skipped"
                    )
                    continue
                run_dir = (tmp / f"run_{rec}").resolve()
                base_dirs = []
                if (run_dir / "summary.json").is_file() and (run_dir.parent / "cams").is_dir():
                    plan = plan or make_cameras(Path(tempfile.mkdtemp()))
                    cams = [((run_dir.parent / "cams").resolve() / c[0].name, *c[1:]) for c in plan]
                    base_dirs = [(run_dir, cams)]
                results.append(evaluate_multi(args.weights, tmp, rec, base_dirs))
        result = {
            "command": "python -m experiments.eval_grouping --multi",
            "jax": jax.__version__,
            "backend": jax.default_backend(),
            "load_average": [round(x, 2) for x in os.getloadavg()],
            "cpus": os.cpu_count(),
            "hdbscan": _hdbscan_note(),
            "runs": results,
        }
        args.out.with_name("eval_grouping_multi.json").write_text(json.dumps(result, indent=1))
        for r in results:
            print_multi(r)
        return 0

    if args.relabel_hours is not None:
        with tempfile.TemporaryDirectory() as tmp:
            result = relabel_scale(Path(tmp), args.relabel_hours)
        result = {
            "command": f"python -m experiments.eval_grouping --relabel-hours {args.relabel_hours}",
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
            "command": "python -m experiments.eval_grouping --names",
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

    recognizers = [r for r in args.recognizers.split(",") if r]
    scales = [float(Fraction(x)) for x in args.scales.split(",") if x]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(args.keep) if args.keep else Path(tmp)
        if not (tmp / "cams").is_dir():
            (tmp / "cams").mkdir(parents=True)
            cams = make_cameras(tmp / "cams")
        else:  # --keep DIR of an earlier call: evaluate its runs again
            cams = make_cameras(Path(tempfile.mkdtemp()))
            cams = [(tmp / "cams" / c[0].name, *c[1:]) for c in cams]
        inputs = [c[0] for c in cams]
        hamilton = shared_path("data", "videos", "fr_short_hamilton_clip.mp4")
        if hamilton is not None and not args.no_hamilton:
            inputs.append(hamilton)
        runs = []
        for scale in scales:
            for rec in recognizers:
                if not _converted(args.weights, rec):
                    print(
                        f"note: recogniser {rec!r} is not converted in the weights folder; skipped"
                    )
                    continue
                runs.append(evaluate_recognizer(args.weights, tmp, cams, inputs, rec, scale))
    out = {
        "command": "python -m experiments.eval_grouping"
        + (" --no-hamilton" if args.no_hamilton else ""),
        "cameras": [
            f"{c[1]} {'first' if str(c[0]).endswith('_a') else 'last'} third ({len(c[2])} frames)"
            for c in cams
        ]
        + (["fr_short_hamilton_clip (distractors)"] if len(inputs) > len(cams) else []),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "thresholds_from_photos": THRESHOLDS_FROM_PHOTOS,
        "runs": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print_tables(out)
    return 0


def _converted(weights, name: str) -> bool:
    from jaxface.weights import default_weights_dir

    root = Path(weights).expanduser() if weights else default_weights_dir()
    return (root / name / "model.json").is_file()


def evaluate_recognizer(weights, tmp: Path, cams, inputs, rec: str, scale: float) -> dict:
    """One job over all cameras with recogniser ``rec`` at ``scale`` (reused from ``tmp`` when there), then the
    threshold sweep, the variants on the split and, at native scale, the partial-gallery naming."""
    run_dir = tmp / (f"run_{rec}" if scale == 1.0 else f"run_{rec}_s{scale:.3f}")
    if (run_dir / "report.json").is_file():
        report = json.loads((run_dir / "report.json").read_text())
    else:
        report = run(weights, run_dir, inputs, rec, scale)
        (run_dir / "report.json").write_text(json.dumps(report, default=str))
    cut = THRESHOLDS_FROM_PHOTOS.get(rec)
    result = evaluate(run_dir, cams, cut)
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
    t0 = time.perf_counter()
    var = variants(run_dir, cams, result["default_threshold"])
    var["elapsed_s"] = round(time.perf_counter() - t0, 2)
    entry = {
        "recognizer": rec,
        "scale": scale,
        "job": job,
        "default": default,
        **result,
        "variants": var,
    }
    if scale == 1.0:
        gallery = tmp / f"partial_gallery_{rec}.db"
        if not gallery.is_file():
            build_partial_gallery(gallery, weights, rec, cut)
        entry["naming"] = naming_partial(run_dir, cams, gallery, tmp, result["default_threshold"])
    return entry


def build_partial_gallery(path: Path, weights, rec: str, threshold: float | None) -> None:
    """Three frames of the middle third of each clip (the third no camera shows: the first, middle and last of it),
    the labelled face, and every photo of identities/ of the two hamilton people (Lin-Manuel Miranda, Alex
    Lacamoire; largest face) so that hamilton's tracks can be named too."""
    from experiments.identity_eval.data import _face_in_box, read_frame
    from jaxface.detector import FaceDetector
    from jaxface.gallery import Gallery
    from jaxface.images import read_image
    from jaxface.recognizer import Recognizer

    det, recog = FaceDetector(weights), Recognizer(weights, rec)
    g = Gallery.create(path, recog.identity, threshold)
    for clip in load_clips():
        n = len(clip.frames)
        third = n // 3
        for i in (third, third + third // 2, n - third - 1):
            image = read_frame(clip.frames[i])
            d = det.detect([image])[0]
            k = _face_in_box(d, clip.boxes[i])
            if k is not None:
                g.add_photo(
                    clip.person, recog.embed_image(image, d.landmarks[k : k + 1])[0], str(i)
                )
    for person in HAMILTON_PEOPLE:
        folder = shared_path("data", "identities", person)
        for photo in sorted(folder.iterdir()) if folder is not None else []:
            image, _ = read_image(photo)
            d = det.detect([image])[0]
            if len(d):
                k = int(
                    np.argmax((d.boxes[:, 2] - d.boxes[:, 0]) * (d.boxes[:, 3] - d.boxes[:, 1]))
                )
                g.add_photo(person, recog.embed_image(image, d.landmarks[k : k + 1])[0], photo.name)
    g.close()


def print_tables(out: dict) -> None:
    for r in out["runs"]:
        d = r["default"]
        print(
            f"\n== {r['recognizer']} at scale {r['scale']:.3f}: cut {r['default_threshold']}, quality floor "
            f"{batch.MIN_GROUP_QUALITY} ({r['tracks']}; job {r['job']['wall_s']} s)"
        )
        print(
            f"default: BCubed F tracks {d['track_level']['bcubed_f']:.3f} (P {d['track_level']['bcubed_precision']:.3f}"
            f" R {d['track_level']['bcubed_recall']:.3f}), faces {d['face_level']['bcubed_f']:.3f}; pairwise F "
            f"{d['track_level']['pairwise_f']:.3f} / {d['face_level']['pairwise_f']:.3f}; the 4 people fall into "
            f"{d['groups_of_labelled_tracks']} groups, {d['people_found_as_one_group']} found as one pure group"
        )
        for floor, sep in r["separation"].items():
            print(
                f"separation, tracks with a face of quality >= {floor[6:]} ({sep['tracks']}): least similar "
                f"same-person pair {sep['least_similar_genuine']}, most similar different-person pair "
                f"{sep['most_similar_impostor']}, gap {sep['gap']}"
            )
        print(
            "threshold sweep (quality-weighted mean templates, floor 0.2 | floor 0): track F / face F"
        )
        for e in r["sweep"]:
            if (
                e["quality_weighted_templates"]
                and e["min_group_quality"] == batch.MIN_GROUP_QUALITY
            ):
                other = next(
                    x
                    for x in r["sweep"]
                    if x["threshold"] == e["threshold"]
                    and x["quality_weighted_templates"]
                    and x["min_group_quality"] == 0.0
                )
                print(
                    f"  t={e['threshold']:.2f}  {e['track_level']['bcubed_f']:.3f} / "
                    f"{e['face_level']['bcubed_f']:.3f}  |  {other['track_level']['bcubed_f']:.3f} / "
                    f"{other['face_level']['bcubed_f']:.3f}"
                )
        v = r["variants"]
        print(
            f"variants at t={v['threshold']} (template, linkage, floor): track F all / half {v['halves'][0]} /"
            f" half {v['halves'][1]}; face F all"
        )
        for row in v["grid"]:
            print(
                f"  {row['template']:9s} {row['linkage']:8s} {row['min_group_quality']:<4}  "
                f"{row['all']['track_level']['bcubed_f']:.3f} / {row['half0']['track_level']['bcubed_f']:.3f}"
                f" / {row['half1']['track_level']['bcubed_f']:.3f}; {row['all']['face_level']['bcubed_f']:.3f}"
            )
        for f in v["folds"]:
            print(
                f"  chosen on {f['chosen_on']}: {f['chosen']} -> on {f['reported_on']} track F "
                f"{f['chosen_track_f_on_report_half']:.3f} (default {f['default_track_f_on_report_half']:.3f}), "
                f"face F {f['chosen_face_f_on_report_half']:.3f} (default {f['default_face_f_on_report_half']:.3f})"
            )
        for h in (r.get("naming") or {}).get("halves", []):
            for variant in ("final_default", "final_groups_named"):
                x = h[variant]
                print(
                    f"  naming, enrolled {h['enrolled']}, {variant:18s}: tracks P {x['precision_tracks']:.3f} "
                    f"R {x['recall_tracks']:.3f}, rows P {x['precision_rows']:.3f} R {x['recall_rows']:.3f}; "
                    f"left-out people named {x.get('left_out_named_tracks', 0)}, background named "
                    f"{x.get('background_named_tracks', 0)}, hamilton tracks named "
                    f"{x.get('hamilton_tracks_named', 0)} ({x.get('hamilton_tracks_named_from_run', 0)} from the run)"
                )


if __name__ == "__main__":
    raise SystemExit(main())
