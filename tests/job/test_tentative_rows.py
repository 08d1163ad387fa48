"""The rows SORT holds back before a track is confirmed (``--min-hits``): kept in the track store's ``tentative``
table while the job runs, added by the batch pass to the CSVs of the tracks that got confirmed, with their final
name (docs/batch.md). The first part builds run folders by hand (no weights); the second runs the job on the shared
footage and checks the added rows against the tracker's own outputs, step by step."""

import json
import sqlite3
from types import SimpleNamespace

import numpy as np
import pytest

from jaxface import batch
from jaxface.batch import finalize, relabel, with_early_rows
from jaxface.gallery import Gallery
from jaxface.pipeline import FacePipeline
from jaxface.trackstore import SCHEMA_VERSION, STORE_FILE, TENTATIVE_TABLE, create_store

IDENTITY = {
    "recognizer": "mobilefacenet",
    "variant": "foamliu-112x112-128d",
    "embedding_size": 4,
    "weights_sha256": "b" * 64,
}


def _unit(k):
    v = np.zeros(4, np.float32)
    v[k] = 1.0
    return v


def _line(frame, tid, x=1.0, score=0.99, name="unknown", sim=-1.0):
    return f"{frame},{tid},{x:.2f},2.00,30.00,30.00,{score:.4f},-1,-1,-1,{name},{sim:.4f}\n"


def _hand_run(out, reported, tentative, recognitions, table=True):
    """One camera 'cam': ``reported`` [(frame, tid)] are the job's CSV rows (frame order), ``tentative`` [(frame,
    tid)] the store's held-back boxes (x1 = 100 + frame, score 0.6), ``recognitions`` {tid: [(frame, k)]} (unit
    embedding along axis k)."""
    out.mkdir(parents=True)
    db = create_store(
        out / STORE_FILE,
        {
            "schema_version": SCHEMA_VERSION,
            "jaxface_version": "test",
            "recognizer": "mobilefacenet",
            "recognizer_identity": json.dumps(IDENTITY),
            "embedding_size": "4",
            "gallery": "",
            "threshold": "0.5",
            "group_threshold": "0.5",
        },
    )
    if not table:
        db.execute(f"DROP TABLE {TENTATIVE_TABLE}")
    for tid, faces in recognitions.items():
        for frame, k in faces:
            db.execute(
                "INSERT INTO recognitions VALUES ('cam', ?, ?, ?, 0.99, 1, 2, 31, 32, 30, NULL, 1, 0.9, ?)",
                (tid, frame - 1, frame, _unit(k).astype("<f4").tobytes()),
            )
    for frame, tid in tentative if table else ():
        db.execute(
            f"INSERT INTO {TENTATIVE_TABLE} VALUES ('cam', ?, ?, ?, 0.6, ?, 2, ?, 32)",
            (tid, frame - 1, frame, 100.0 + frame, 130.0 + frame),
        )
    db.commit()
    db.close()
    (out / "cam.csv").write_text("".join(_line(f, t) for f, t in reported))
    summary = {
        "status": "complete",
        "cameras": {"cam": {"path": "cam", "kind": "video", "fps": 10.0, "csv": "cam.csv"}},
        "identities": {},
        "errors": [],
        "run": {},
    }
    (out / "summary.json").write_text(json.dumps(summary))
    return out


def _rows(out):
    return [line.split(",") for line in (out / "cam.csv").read_text().splitlines()]


def _tracks(out):
    db = sqlite3.connect(out / STORE_FILE)
    rows = {
        t: (i, first, last, n)
        for t, i, first, last, n in db.execute(
            "SELECT track_id, identity, first_frame, last_frame, num_rows FROM tracks"
        )
    }
    db.close()
    return rows


# ---- by hand -----------------------------------------------------------------------------------------------------
def test_early_rows_join_their_confirmed_track_with_its_final_name(tmp_path):
    # track 1 born at frame 1, reported from 4 (frames 1-3 held back); track 2 never confirmed; track 3 reported on
    # 2-3 (the stream's first frames), lost, re-acquired at 6 (held back 6-7), reported from 8
    reported = [(2, 3), (3, 3), (4, 1), (5, 1), (8, 3)]
    tentative = [(1, 1), (2, 1), (3, 1), (5, 2), (6, 2), (6, 3), (7, 3)]
    run = _hand_run(
        tmp_path / "run", reported, tentative, {1: [(1, 0)], 2: [(5, 1)], 3: [(2, 1), (6, 2)]}
    )
    g = Gallery.create(tmp_path / "g.db", IDENTITY, 0.5)
    g.add_photo("alice", _unit(0), "alice.jpg")
    info = finalize(run, g, 0.5)
    rows = _rows(run)
    # frame order; within a frame the job's rows first, then the added ones by track id
    assert [(int(r[0]), int(r[1])) for r in rows] == [
        (1, 1), (2, 3), (2, 1), (3, 3), (3, 1), (4, 1), (5, 1), (6, 3), (7, 3), (8, 3)
    ]  # fmt: skip
    added = [r for r in rows if float(r[6]) == 0.6]
    assert len(added) == info["early_rows"] == 5
    # the added rows are the stored boxes, formatted as the job formats rows, with the track's final name
    assert ",".join(added[0]) == "1,1,101.00,2.00,30.00,30.00,0.6000,-1,-1,-1,alice,1.0000"
    assert {r[10] for r in rows if r[1] == "1"} == {"alice"}
    assert len({r[10] for r in rows if r[1] == "3"}) == 1
    assert not any(r[1] == "2" for r in rows)  # never confirmed: not reported, as SORT
    tracks = _tracks(run)
    assert tracks[1] == ("alice", 1, 5, 5) and tracks[3][1:] == (2, 8, 5) and 2 not in tracks
    summary = json.loads((run / "summary.json").read_text())
    assert summary["identities"]["alice"]["cameras"]["cam"]["first_frame"] == 1
    assert summary["identities"]["alice"]["cameras"]["cam"]["frames"] == 5
    # relabelling reads the rewritten CSVs: nothing is added twice, the outputs stay the same
    before = (run / "cam.csv").read_bytes(), _tracks(run)
    g.close()
    assert relabel(run, tmp_path / "g.db")["early_rows"] == 0
    assert ((run / "cam.csv").read_bytes(), _tracks(run)) == before


def test_early_rows_count_for_cannot_link_and_first_appearance(tmp_path):
    # tracks 1 and 2 look alike and never share a reported frame, but 2's held-back frames overlap 1's rows:
    # they are two people; without the early rows they would be grouped together
    reported = [(1, 1), (2, 1), (3, 1), (7, 2), (8, 2)]
    tentative = [(3, 2), (4, 2), (5, 2), (6, 2)]
    recognitions = {1: [(1, 0)], 2: [(3, 0)]}
    early = _hand_run(tmp_path / "early", reported, tentative, recognitions)
    finalize(early)
    t = _tracks(early)
    assert t[1][0] == "unknown-1" and t[2][0] == "unknown-2" and t[2][1] == 3
    plain = _hand_run(tmp_path / "plain", reported, tentative, recognitions)
    info = finalize(plain, early_rows=False)
    t = _tracks(plain)
    assert info["early_rows"] == 0 and t[1][0] == t[2][0] == "unknown-1" and t[2][1] == 7
    assert [(int(r[0]), int(r[1])) for r in _rows(plain)] == reported


def test_online_and_older_stores_keep_the_rows_the_job_wrote(tmp_path):
    reported = [(4, 1), (5, 1)]
    tentative = [(1, 1), (2, 1), (3, 1)]
    online = _hand_run(tmp_path / "online", reported, tentative, {1: [(1, 0)]})
    job_csv = (online / "cam.csv").read_bytes()
    info = finalize(online, online=True)
    assert info["early_rows"] == 0 and (online / "cam.csv").read_bytes() == job_csv
    assert _tracks(online)[1][1:] == (4, 5, 2)
    # a store written before the tentative table existed: the batch pass works as before
    old = _hand_run(tmp_path / "old", reported, tentative, {1: [(1, 0)]}, table=False)
    info = finalize(old)
    assert info["early_rows"] == 0 and [int(r[0]) for r in _rows(old)] == [4, 5]


def test_with_early_rows_merges_by_frame():
    lines = [_line(2, 1), _line(2, 5), _line(5, 1)]
    early = {1: ["a\n"], 2: ["b\n", "c\n"], 3: ["d\n"], 9: ["e\n"]}
    merged = [line for _, line in with_early_rows(lines, early)]
    assert merged == ["a\n", lines[0], lines[1], "b\n", "c\n", "d\n", lines[2], "e\n"]
    assert [n for n, _ in with_early_rows(lines, {})] == [1, 2, 3]


def test_tentative_rows_are_the_matched_unreported_live_slots():
    """The pipeline's function on hand-made tracker outputs (2 cameras x 4 slots)."""
    tracks = SimpleNamespace(
        ids=np.array([[1, 2, 3, 4], [1, 2, 0, 0]], np.int32),
        alive=np.array([[1, 1, 1, 0], [1, 1, 0, 0]], bool),
        reported=np.array([[1, 0, 0, 0], [0, 0, 0, 0]], bool),
        det_index=np.array([[0, 1, -1, 2], [0, 1, -1, -1]], np.int32),
        boxes_xyxy=np.arange(32, dtype=np.float32).reshape(2, 4, 4),
    )
    dets = SimpleNamespace(scores=np.array([[0.9, 0.8, 0.7], [0.6, 0.5, 0.4]], np.float32))
    scale = np.array([[2.0, 3.0, 2.0, 3.0], [1.0, 1.0, 1.0, 1.0]], np.float32)
    rows = FacePipeline.tentative_rows(
        tracks, dets, np.array([7, 9]), np.array([True, False]), scale
    )
    # camera 0: slot 1 only (slot 0 reported, slot 2 not matched, slot 3 dead); camera 1 had no valid frame
    assert rows == [[(2, 7, (8.0, 15.0, 12.0, 21.0), pytest.approx(0.8))], []]


# ---- the job on real footage ---------------------------------------------------------------------------------
_PIPES = {}


def _job(weights_dir, inputs, out, record=None, **kwargs):
    from jaxface.job.sinks import DirectorySink
    from jaxface.run import run_with_store

    if (
        weights_dir not in _PIPES
    ):  # one pipeline (its models loaded once) for the runs of this module
        _PIPES[weights_dir] = FacePipeline(None, weights_dir)
    pipe = _PIPES[weights_dir]
    pipe.__dict__.pop("rows_for_step", None)
    if record is not None:  # every step's tracker outputs, as rows_for_step sees them
        original = pipe.rows_for_step

        def rows_for_step(tracks, detections, identities, numbers, valid, scale_back, **kw):
            record.append((tracks, detections, np.array(numbers), np.array(valid), scale_back))
            return original(tracks, detections, identities, numbers, valid, scale_back, **kw)

        pipe.rows_for_step = rows_for_step
    every = kwargs.pop("checkpoint_every", 100)
    sink = DirectorySink(out, checkpoint_every=every)
    return run_with_store(pipe, inputs, sink, progress=False, **kwargs)


@pytest.mark.slow
def test_added_rows_are_the_held_back_detections_of_confirmed_tracks(
    weights_dir, tmp_path, monkeypatch
):
    from conftest import require_shared

    from jaxface.job import sinks

    video = require_shared("data", "videos", "fr_short_hamilton_clip.mp4")
    inputs = [str(video)]
    record = []
    kw = dict(max_frames=40, checkpoint_every=10)
    report = _job(weights_dir, inputs, tmp_path / "full", record, **kw)
    assert report["status"] == "complete"
    out = tmp_path / "full"
    cam = "fr_short_hamilton_clip"
    job_rows = (out / ".jaxface_online" / f"{cam}.csv").read_text().splitlines()
    final_rows = (out / f"{cam}.csv").read_text().splitlines()
    job_keys = {tuple(map(int, r.split(",")[:2])) for r in job_rows}
    confirmed = {t for _, t in job_keys}
    # independently of the store: what the tracker held back, step by step, for the tracks it reported later
    expected = {}
    for tracks, dets, numbers, valid, scale_back in record:
        if not valid[0]:
            continue
        for s in np.nonzero(tracks.alive[0] & ~tracks.reported[0] & (tracks.det_index[0] >= 0))[0]:
            tid = int(tracks.ids[0, s])
            if tid in confirmed:
                box = tracks.boxes_xyxy[0, s] * scale_back[0]
                score = dets.scores[0, tracks.det_index[0, s]]
                x1, y1, x2, y2 = (float(v) for v in box)
                cols = f"{x1:.2f},{y1:.2f},{x2 - x1:.2f},{y2 - y1:.2f},{float(score):.4f}"
                expected[(int(numbers[0]), tid)] = cols
    assert len(expected) >= 5, "the clip should hold back a few frames of confirmed tracks"
    final = {tuple(map(int, r.split(",")[:2])): r.split(",") for r in final_rows}
    assert len(final) == len(final_rows)  # no (frame, track) twice
    added = {k: v for k, v in final.items() if k not in job_keys}
    assert {k: ",".join(v[2:7]) for k, v in added.items()} == expected
    assert report["batch"]["early_rows"] == len(expected)
    # every row of a track, added or not, carries the track's final name from the store
    db = sqlite3.connect(out / STORE_FILE)
    names = {
        t: (i, f"{s:.4f}")
        for t, i, s in db.execute("SELECT track_id, identity, similarity FROM tracks")
    }
    spans = {
        t: (a, b, n)
        for t, a, b, n in db.execute(
            "SELECT track_id, first_frame, last_frame, num_rows FROM tracks"
        )
    }
    db.close()
    assert all((v[10], v[11]) == names[k[1]] for k, v in final.items())
    for t in confirmed:
        frames = [f for f, tid in final if tid == t]
        assert spans[t] == (min(frames), max(frames), len(frames))
    # the job's rows are kept as they were but for the name (sorted by frame, the job's order within a frame)
    assert [r.split(",")[:10] for r in job_rows] == [
        r.split(",")[:10] for r in final_rows if tuple(map(int, r.split(",")[:2])) in job_keys
    ]
    assert [int(r.split(",")[0]) for r in final_rows] == sorted(
        int(r.split(",")[0]) for r in final_rows
    )

    # interrupted and resumed: the same tentative table and the same final CSV
    original = sinks.DirectorySink.write
    calls = {"n": 0}

    def interrupting_write(self, c, rows, frame=None, scale=1.0):
        calls["n"] += 1
        if calls["n"] == 25:
            raise KeyboardInterrupt
        return original(self, c, rows, frame, scale)

    monkeypatch.setattr(sinks.DirectorySink, "write", interrupting_write)
    part = tmp_path / "part"
    assert _job(weights_dir, inputs, part, **kw)["status"] == "interrupted"
    monkeypatch.setattr(sinks.DirectorySink, "write", original)
    assert _job(weights_dir, inputs, part, resume=True, **kw)["status"] == "complete"

    def table(run):
        db = sqlite3.connect(run / STORE_FILE)
        rows = list(db.execute(f"SELECT * FROM {TENTATIVE_TABLE} ORDER BY step, camera, track_id"))
        db.close()
        return rows

    assert table(part) == table(out) and len(table(out)) >= len(expected)
    assert (part / f"{cam}.csv").read_bytes() == (out / f"{cam}.csv").read_bytes()
    assert batch.relabel(out, no_gallery=True)["early_rows"] == 0
    assert (out / f"{cam}.csv").read_text().splitlines() == final_rows


def test_the_store_sink_forgets_ended_tracks_at_checkpoints():
    """What the sink keeps in RAM per track (best thumbnail qualities) is dropped when the track has ended."""
    from jaxface.job.store_sink import StoreSink

    sink = StoreSink.__new__(StoreSink)
    sink.names = ["a", "b"]
    sink._best = {("a", 1): [0.9], ("a", 2): [0.5], ("b", 1): [0.7], ("b", 7): [0.1]}
    live = SimpleNamespace(tracks={(0, 2): object(), (1, 7): object(), (1, 9): object()})
    sink._forget_dead(live)
    assert sink._best == {("a", 2): [0.5], ("b", 7): [0.1]}
