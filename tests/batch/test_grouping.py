"""Grouping of unenrolled tracks and groups taking a name from the run (jaxface.batch; docs/batch.md).

Small run folders built by hand (a track store, CSVs and a summary with 8-d embeddings); no weights needed.
"""

import json
import sqlite3

import cv2
import numpy as np
import pytest

from jaxface import batch
from jaxface.batch import (
    TrackEvidence,
    finalize,
    group_tracks,
    name_groups_from_run,
    thumbnail_exposure,
    track_similarity,
)
from jaxface.gallery import Gallery
from jaxface.trackstore import SCHEMA_VERSION, STORE_FILE, create_store

IDENTITY = {
    "recognizer": "mobilefacenet",
    "variant": "foamliu-112x112-128d",
    "embedding_size": 8,
    "weights_sha256": "b" * 64,
}


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def _e(*pairs):
    """An 8-d unit vector from (axis, weight) pairs."""
    v = np.zeros(8)
    for k, w in pairs:
        v[k] = w
    return _unit(v)


def _jpeg(grey: int) -> bytes:
    return cv2.imencode(".jpg", np.full((112, 112, 3), grey, np.uint8))[1].tobytes()


def _run(out, cameras, thumbs=None):
    """A finished run folder: cameras = {camera: {track id: [(frame, embedding, quality)]}}; every listed face is
    a CSV row and a stored recognition; thumbs = {(camera, track id): [(quality, jpeg)]} (default: one grey
    crop per face)."""
    out.mkdir(parents=True)
    db = create_store(
        out / STORE_FILE,
        {
            "schema_version": SCHEMA_VERSION,
            "jaxface_version": "test",
            "recognizer": IDENTITY["recognizer"],
            "recognizer_identity": json.dumps(IDENTITY),
            "embedding_size": "8",
            "gallery": "",
            "threshold": "0.5",
            "group_threshold": "0.5",
        },
    )
    summary = {"status": "complete", "cameras": {}, "identities": {}, "errors": [], "run": {}}
    for cam, tracks in cameras.items():
        lines = []
        for tid, faces in tracks.items():
            for frame, emb, q in faces:
                lines.append((frame, tid))
                db.execute(
                    "INSERT INTO recognitions VALUES (?, ?, ?, ?, 0.99, 1, 2, 31, 32, 30, NULL, 1, ?, ?)",
                    (cam, tid, frame - 1, frame, q, np.asarray(emb, "<f4").tobytes()),
                )
            for k, (q, jpeg) in enumerate(
                (thumbs or {}).get((cam, tid), [(q, _jpeg(128)) for _, _, q in faces])
            ):
                db.execute(
                    "INSERT INTO thumbnails VALUES (?, ?, -1, ?, ?, ?, ?)",
                    (cam, tid, faces[0][0], q, jpeg, k),
                )
        text = "".join(
            f"{f},{t},1.00,2.00,30.00,30.00,0.9900,-1,-1,-1,unknown,-1.0000\n"
            for f, t in sorted(lines)
        )
        (out / f"{cam}.csv").write_text(text)
        summary["cameras"][cam] = {"path": cam, "kind": "video", "fps": 10.0, "csv": f"{cam}.csv"}
    db.commit()
    db.close()
    (out / "summary.json").write_text(json.dumps(summary))
    return out


def _gallery(path, people, threshold=0.5):
    g = Gallery.create(path, IDENTITY, threshold)
    for name, emb in people:
        g.add_photo(name, np.asarray(emb, np.float32), f"{name}.jpg")
    return g


def _labels(out):
    db = sqlite3.connect(out / STORE_FILE)
    rows = dict(
        ((c, t), i) for c, t, i in db.execute("SELECT camera, track_id, identity FROM tracks")
    )
    db.close()
    summary = json.loads((out / "summary.json").read_text())
    for cam, info in summary["cameras"].items():  # every CSV row carries its track's label
        for line in (out / info["csv"]).read_text().splitlines():
            f = line.split(",")
            assert f[10] == rows[(cam, int(f[1]))], line
    return rows


def _ev(*embeddings, quality=None):
    ev = TrackEvidence("cam", 1)
    for k, e in enumerate(embeddings):
        ev.steps.append(k)
        ev.frames.append(k + 1)
        ev.quality.append(1.0 if quality is None else quality[k])
        ev.embeddings.append(np.asarray(e, np.float32))
    return ev


# ---- how tracks are compared -----------------------------------------------------------------------------------
def test_track_similarity_modes_against_hand_computed_values():
    a = _ev(_e((0, 1)), _e((1, 1)))
    b = _ev(_e((0, 1)), _e((2, 1)))
    # mean templates: (e0 + e1)/sqrt2 . (e0 + e2)/sqrt2 = 1/2
    assert track_similarity([a, b], "mean")[0, 1] == pytest.approx(0.5)
    # exemplars: pair cosines 1, 0, 0, 0 -> the mean of the 3 largest is 1/3
    assert track_similarity([a, b], "exemplars")[0, 1] == pytest.approx(1 / 3)
    assert track_similarity([a, b], "exemplars", pairs=1)[0, 1] == pytest.approx(1.0)
    # medoid: of e0, (e0 + e1)/sqrt2, e1 the middle one is closest to the others
    c = _ev(_e((0, 1)), _e((0, 1), (1, 1)), _e((1, 1)))
    assert np.allclose(c.medoid(), _e((0, 1), (1, 1)))
    assert track_similarity([c, _ev(_e((0, 1)))], "medoid")[0, 1] == pytest.approx(np.sqrt(0.5))
    # quality weights the mean template only
    w = _ev(_e((0, 1)), _e((1, 1)), quality=[1.0, 0.0])
    assert track_similarity([w, _ev(_e((0, 1)))], "mean")[0, 1] == pytest.approx(1.0)
    assert track_similarity([w, _ev(_e((0, 1)))], "mean", weighted=False)[0, 1] == pytest.approx(
        np.sqrt(0.5)
    )
    with pytest.raises(ValueError, match="template must be one of"):
        track_similarity([a, b], "max")


def test_both_linkages_keep_cannot_link_and_single_is_refused():
    t = np.stack([_e((0, 1)), _e((0, 1), (1, 0.05)), _e((0, 1), (2, 0.05)), _e((3, 1))])
    for method in batch.LINKAGES:
        labels = group_tracks(t, [], 0.5, method)
        assert labels[0] == labels[1] == labels[2] != labels[3]
        labels = group_tracks(t, [(0, 1)], 0.5, method)  # 0 and 1 seen together: two people
        assert labels[0] != labels[1] and labels[2] in (labels[0], labels[1])
    # complete linkage needs every pair over the cut: 2 is close to 1 (0.8) but not to 0 (0.45); the mean
    # (0.625) passes a 0.6 cut, the worst pair does not
    sim = np.array([[1.0, 0.9, 0.45], [0.9, 1.0, 0.8], [0.45, 0.8, 1.0]])
    assert len(set(group_tracks(None, [], 0.6, "average", similarity=sim))) == 1
    assert len(set(group_tracks(None, [], 0.6, "complete", similarity=sim))) == 2
    # a precomputed similarity gives the same groups as the templates it came from
    sim = t @ t.T
    assert list(group_tracks(None, [(0, 1)], 0.5, similarity=sim)) == list(
        group_tracks(t, [(0, 1)], 0.5)
    )
    with pytest.raises(ValueError, match="linkage must be one of"):
        group_tracks(t, [], 0.5, "single")


# ---- groups taking a name from the run -------------------------------------------------------------------------
def test_name_groups_from_run_rule():
    # tracks 0, 1: a group; 2, 3: alice's named tracks; 4: bob's
    sim = np.eye(5)
    for i, j, s in [(0, 2, 0.7), (0, 3, 0.5), (1, 2, 0.6), (1, 3, 0.6), (0, 4, 0.2), (1, 4, 0.1)]:
        sim[i, j] = sim[j, i] = s
    groups, named = {7: [0, 1]}, {"alice": [2, 3], "bob": [4]}
    # mean of the four group-alice cosines 0.6 >= 0.55: the group takes alice's name with that similarity
    got = name_groups_from_run(groups, named, sim, set(), 0.55)
    assert got == {7: ("alice", pytest.approx(0.6))}
    assert name_groups_from_run(groups, named, sim, set(), 0.65) == {}  # below the cut
    # one group track seen in a frame with one of alice's tracks: different people, no name
    assert name_groups_from_run(groups, named, sim, {(3, 1)}, 0.55) == {}
    # two names both over the cut: ambiguous, no name
    sim[0, 4] = sim[4, 0] = sim[1, 4] = sim[4, 1] = 0.9
    assert name_groups_from_run(groups, named, sim, set(), 0.55) == {}


def test_a_group_close_to_a_named_persons_tracks_takes_the_name(tmp_path):
    photo = _e((0, 1), (1, 1))  # alice's gallery photo
    seen = _e((0, 1), (1, 0.5))  # alice as this run saw her, well named
    hard = _e((0, 1), (1, -0.35), (2, 0.3))  # alice in bad light: under the gallery threshold
    # the case needs: named by the gallery, not named by the gallery, close to the named track
    assert photo @ seen >= 0.5 > photo @ hard and seen @ hard >= 0.5
    bob = _e((5, 1))
    cams = {
        "camA": {1: [(1, seen, 0.9), (2, seen, 0.9)], 2: [(5, bob, 0.9)]},
        "camB": {3: [(1, hard, 0.8), (2, hard, 0.8)], 4: [(3, _e((5, 1), (6, 0.1)), 0.8)]},
    }
    run = _run(tmp_path / "run", cams)
    g = _gallery(tmp_path / "g.db", [("alice", photo)])
    info = finalize(run, g, 0.5, name_groups=False)
    labels = _labels(run)
    assert labels[("camA", 1)] == "alice"
    assert labels[("camB", 3)].startswith("unknown-") and info["tracks_named_from_run"] == 0
    info = finalize(run, g, 0.5, name_groups=True)
    labels = _labels(run)
    assert labels[("camB", 3)] == "alice" and info["tracks_named_from_run"] == 1
    # bob is not enrolled: his group keeps a group label, renumbered without gaps
    assert labels[("camA", 2)] == labels[("camB", 4)] == "unknown-1"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["run"]["batch"]["groups_take_names_from_run"] is True
    assert set(summary["groups"]) == {"unknown-1"} and "alice" in summary["identities"]
    # the rows of the renamed track carry its mean similarity to alice's tracks
    row = (run / "camB.csv").read_text().splitlines()[0].split(",")
    assert row[10] == "alice" and float(row[11]) == pytest.approx(seen @ hard, abs=1e-4)
    # the default is NAME_GROUPS; relabel takes the same option
    batch.relabel(run, g.path, name_groups=False)
    assert _labels(run)[("camB", 3)].startswith("unknown-")
    # the same group, once one of its tracks is seen in a frame together with an alice track: not alice
    cams["camC"] = {5: [(1, seen, 0.9)], 6: [(1, hard, 0.8)]}
    run = _run(tmp_path / "run2", cams)
    finalize(run, g, 0.5, name_groups=True)
    labels = _labels(run)
    assert labels[("camC", 5)] == "alice"
    assert labels[("camB", 3)] == labels[("camC", 6)] and labels[("camB", 3)].startswith("unknown-")
    g.close()


def test_without_a_named_track_nothing_takes_a_name(tmp_path):
    hard = _e((0, 1), (1, -0.35), (2, 0.3))
    run = _run(tmp_path / "run", {"cam": {1: [(1, hard, 0.9)], 2: [(3, hard, 0.9)]}})
    g = _gallery(tmp_path / "g.db", [("alice", _e((0, 1), (1, 1)))])
    info = finalize(run, g, 0.5, name_groups=True)
    assert set(_labels(run).values()) == {"unknown-1"} and info["tracks_named_from_run"] == 0
    g.close()


# ---- thumbnails --------------------------------------------------------------------------------------------------
def test_thumbnail_exposure_values():
    assert thumbnail_exposure(_jpeg(128)) == pytest.approx(1.0)
    assert thumbnail_exposure(_jpeg(0)) == pytest.approx(0.0, abs=0.02)
    assert thumbnail_exposure(_jpeg(35)) == pytest.approx(0.5, abs=0.03)
    assert thumbnail_exposure(_jpeg(255)) == pytest.approx(0.0, abs=0.03)
    assert thumbnail_exposure(b"not a jpeg") == 0.0 and thumbnail_exposure(b"") == 0.0
    # only the face (the centre) counts: a bright border around a black face is dark
    img = np.full((112, 112, 3), 250, np.uint8)
    img[16:96, 16:96] = 5
    assert thumbnail_exposure(cv2.imencode(".jpg", img)[1].tobytes()) < 0.1


def test_a_dark_thumbnail_ranks_after_a_well_exposed_one(tmp_path):
    e = _e((0, 1))
    thumbs = {("cam", 1): [(0.9, _jpeg(8)), (0.6, _jpeg(120)), (0.5, _jpeg(30)), (0.3, b"x")]}
    run = _run(tmp_path / "run", {"cam": {1: [(1, e, 0.9), (2, e, 0.6)]}}, thumbs)
    finalize(run, None)
    db = sqlite3.connect(run / STORE_FILE)
    ranks = dict(db.execute("SELECT rank, quality FROM thumbnails WHERE track_id = 1"))
    db.close()
    # 0.6 x 1 > 0.5 x 0.43 > 0.9 x 0.11; the undecodable crop is dropped (3 kept)
    assert ranks == {0: pytest.approx(0.6), 1: pytest.approx(0.5), 2: pytest.approx(0.9)}


# ---- grouping across recordings: weak tracks, the rule before, the explanation ----------------------------------
def _at(cos, axis=1):
    """A unit vector at cosine ``cos`` to axis 0."""
    return _e((0, cos), (axis, np.sqrt(1 - cos**2)))


def test_a_weak_track_joins_a_group_only_on_strong_evidence():
    from jaxface.batch.grouping import WEAK_EVIDENCE, GroupingRule, cluster_tracks

    strong = [_ev(_e((0, 1)), _e((0, 1)), quality=[0.9, 0.9]) for _ in range(2)]
    near = _ev(_at(0.55), quality=[0.3])  # over the cut, under cut + STRONG_MARGIN; evidence 0.3
    close = _ev(_at(0.8, 2), quality=[0.3])  # over cut + STRONG_MARGIN
    assert 0.3 < WEAK_EVIDENCE
    tracks = strong + [near, close]
    labels, how = cluster_tracks(tracks, [], 0.44)
    assert labels[0] == labels[1] == labels[3] != labels[2]
    assert how[int(labels[0])]["weakest_link"] == pytest.approx(
        0.8
    )  # the weak track's link is the weakest
    assert how[int(labels[2])]["weakest_link"] is None  # one track
    # the grouping before (every usable track in one average-linkage pass) takes the near one in as well
    before, _ = cluster_tracks(tracks, [], 0.44, GroupingRule(weak_evidence=0.0))
    assert len(set(before)) == 1
    # the same face with enough evidence is not weak: it joins at the ordinary cut
    labels, _ = cluster_tracks(strong + [_ev(_at(0.55), _at(0.55), quality=[0.3, 0.3])], [], 0.44)
    assert len(set(labels)) == 1
    # cannot-link holds for a weak track: seen together with a member, it stays out
    labels, _ = cluster_tracks(tracks, [(3, 0)], 0.44)
    assert labels[3] != labels[0]
    # a weak track that two groups would take is ambiguous: it stays out
    other = [_ev(_e((3, 1)), _e((3, 1)), quality=[0.9, 0.9]) for _ in range(2)]
    mid = _ev(_e((0, 1), (3, 1)), quality=[0.3])  # cosine 0.71 to both groups
    labels, _ = cluster_tracks(strong + other + [mid], [], 0.44)
    assert labels[0] != labels[2] and labels[4] not in (labels[0], labels[2])
    # weak tracks close only to each other are grouped among themselves, at the strong cut
    pair = [_ev(_e((5, 1)), quality=[0.3]), _ev(_e((5, 1), (6, 0.2)), quality=[0.3])]
    labels, _ = cluster_tracks(strong + pair, [], 0.44)
    assert labels[2] == labels[3] != labels[0]


def test_no_weak_evidence_is_the_average_linkage_before():
    from jaxface.batch.grouping import GroupingRule, cluster_tracks

    rng = np.random.default_rng(3)
    centres = rng.standard_normal((4, 8))
    tracks = []
    for i in range(24):
        v = centres[i % 4] + 0.6 * rng.standard_normal(8)
        tracks.append(_ev(_unit(v), quality=[0.1 + 0.8 * rng.random()]))
    cannot = [(0, 4), (1, 5), (2, 10)]
    sim = track_similarity(tracks)
    old = group_tracks(None, cannot, 0.44, similarity=sim)
    new, how = cluster_tracks(tracks, cannot, 0.44, GroupingRule(weak_evidence=0.0), similarity=sim)

    def partition(labels):
        return sorted(sorted(np.flatnonzero(labels == x).tolist()) for x in set(labels.tolist()))

    assert partition(old) == partition(new) and len(set(old.tolist())) > 1
    for info in how.values():  # a group's weakest link reaches the cut; another group does not
        if info["weakest_link"] is not None:
            assert info["weakest_link"] >= 0.44 - 1e-9
        assert info["closest_other"] is None or info["closest_other"] < 0.44 + 1e-9
    with pytest.raises(ValueError, match="weak_evidence and strong_margin must be >= 0"):
        GroupingRule(weak_evidence=-1.0)


def test_summary_says_how_sure_each_group_is(tmp_path):
    a, b = _e((0, 1)), _e((0, 1), (1, 0.5))  # cosine 0.894
    cams = {
        "camA": {1: [(1, a, 0.9), (2, a, 0.9)], 2: [(1, _e((4, 1)), 0.9), (2, _e((4, 1)), 0.9)]},
        "camB": {3: [(5, b, 0.9), (6, b, 0.9)]},
    }
    run = _run(tmp_path / "run", cams)
    info = finalize(run, None)
    summary = json.loads((run / "summary.json").read_text())
    groups = summary["groups"]
    assert info["groups"] == 2 and set(groups) == {"unknown-1", "unknown-2"}
    two = next(g for g in groups.values() if g["grouping"]["tracks"] == 2)
    one = next(g for g in groups.values() if g["grouping"]["tracks"] == 1)
    assert two["grouping"]["weakest_link"] == pytest.approx(float(a @ b), abs=1e-4)
    assert one["grouping"]["weakest_link"] is None
    # camA's two tracks are seen together: never candidates for one another; camB's is
    assert two["grouping"]["closest_other"] is None
    assert one["grouping"]["closest_other"] is None
    assert two["grouping"]["cut"] == 0.5
    assert {"cameras", "total_frames"} <= set(two)  # the existing fields stay
    assert "evidence <" in summary["run"]["batch"]["clustering"]


def test_the_optional_link_pass_joins_groups_whose_best_faces_agree():
    from jaxface.batch.grouping import GroupingRule, best_face_similarity, cluster_tracks

    # one person in two recordings: the best (sharpest) faces agree, the rest differ, so the mean templates are
    # only 0.33 alike (under the cut) while the best faces are one face
    e0, e1, e2 = _e((0, 1)), _e((1, 1)), _e((2, 1))
    one = _ev(e0, e0, e1, e1, e1, quality=[0.95, 0.95, 0.9, 0.9, 0.9])
    two = _ev(e0, e0, e2, e2, e2, quality=[0.95, 0.95, 0.9, 0.9, 0.9])
    other = _ev(_e((4, 1)), _e((4, 1)), quality=[0.9, 0.9])
    tracks = [one, two, other]
    assert track_similarity(tracks)[0, 1] == pytest.approx(0.331, abs=0.01)
    np.testing.assert_allclose(best_face_similarity(tracks)[0, 1], 1.0, atol=1e-6)
    labels, _ = cluster_tracks(tracks, [], 0.44)  # the default: no link pass
    assert len(set(labels.tolist())) == 3
    rule = GroupingRule(link_margin=0.06)
    labels, how = cluster_tracks(tracks, [], 0.44, rule)
    assert labels[0] == labels[1] != labels[2]
    assert how[int(labels[0])]["weakest_link"] == pytest.approx(1.0, abs=1e-6)
    assert "best face pairs reach the cut + 0.06" in rule.describe()
    # seen together once, the two are never joined; a floor over their mean faces keeps them apart too
    labels, _ = cluster_tracks(tracks, [(0, 1)], 0.44, rule)
    assert labels[0] != labels[1]
    labels, _ = cluster_tracks(tracks, [], 0.44, GroupingRule(link_margin=0.06, link_floor=0.5))
    assert labels[0] != labels[1]
    with pytest.raises(ValueError, match="link_faces and link_pairs must be >= 1"):
        GroupingRule(link_faces=0)
