"""The multi-camera job end to end on real footage, plus its robustness: bad inputs, full disk, interrupt + resume."""

import csv
import json
import re

import cv2
import numpy as np
import pytest
from conftest import require_shared

from jaxface.cli import main
from jaxface.gallery import Gallery
from jaxface.images import read_image
from jaxface.job.config import PipelineConfig
from jaxface.job.identities import TrackIdentities
from jaxface.job.steps import detect_track_step
from jaxface.pipeline import FacePipeline

pytestmark = pytest.mark.slow

YTF = ["Aaron_Guiel", "Agbani_Darego", "Aishwarya_Rai", "Albert_Brooks"]
HAMILTON_PEOPLE = [
    "lin_manuel_miranda",
    "alex_lacamoire",
    "obama",
    "biden",
    "kit_harington",
    "rose_leslie",
]


def _ytf_clip(person):
    root = require_shared("data", "youtube_faces", person)
    clip = next(p for p in sorted(root.iterdir()) if p.is_dir())
    labels = {}
    for line in (root / f"{person}{clip.name}.labeled_faces.txt").read_text().splitlines():
        parts = line.split(",")
        name = parts[0].replace("\\", "/").split("/")[-1]
        cx, cy, w, h = (float(v) for v in parts[2:6])
        labels[name] = (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)
    return clip, labels


def _enrol(pipe, gallery_path, items):
    """items: (name, image) or (name, image, its detections) tuples; each image must show a detected face."""
    gallery = Gallery.create(gallery_path, pipe.recognizer.identity)
    for name, image, *known in items:
        det = known[0] if known else pipe.detector.detect([image])[0]
        assert len(det) >= 1, name
        biggest = int(
            np.argmax((det.boxes[:, 2] - det.boxes[:, 0]) * (det.boxes[:, 3] - det.boxes[:, 1]))
        )
        emb = pipe.recognizer.embed_image(image, det.landmarks[biggest : biggest + 1])
        gallery.add_photo(name, emb[0], f"{name}-{len(gallery.photos())}")
    return gallery


@pytest.fixture(scope="module")
def ytf_setup(weights_dir, tmp_path_factory):
    """The 4 YouTube Faces clips, each person enrolled from the first three frames of their clip."""
    pipe = FacePipeline(None, weights_dir)
    items, clips = [], []
    for person in YTF:
        clip, labels = _ytf_clip(person)
        frames = sorted(labels)
        clips.append((clip, labels))
        for name in frames[:3]:
            items.append((person, read_image(clip / name)[0]))
    path = tmp_path_factory.mktemp("gallery") / "ytf.db"
    gallery = _enrol(pipe, path, items)
    return path, gallery, clips


def _read_csv(path):
    with open(path) as f:
        return [r for r in csv.reader(f)]


def test_four_youtube_cameras_named_right_one_compile(weights_dir, ytf_setup, tmp_path):
    gallery_path, gallery, clips = ytf_setup
    pipe = FacePipeline(gallery, weights_dir)
    before = detect_track_step._cache_size()
    out = tmp_path / "out"
    report = pipe.run([str(c) for c, _ in clips], out, progress=False, max_frames=100)
    # cameras of 4 lengths (one ends at frame 76) and varying face counts: one compiled detect+track step
    assert detect_track_step._cache_size() - before <= 1
    assert report["status"] == "complete" and report["errors"] == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "complete"
    for _cam_name, info in summary["cameras"].items():
        assert (out / info["csv"]).is_file()
    names_by_cam = {}
    for (clip, labels), person in zip(clips, YTF):
        cam = next(n for n, i in summary["cameras"].items() if i["path"] == str(clip))
        rows = _read_csv(out / f"{cam}.csv")
        frames = sorted(labels)
        assert rows, f"no tracks on {cam}"
        on_person = named = 0
        for r in rows:
            frame, left, top, w, h, ident = int(r[0]), *map(float, r[2:6]), r[10]
            label = labels.get(frames[frame - 1]) if frame - 1 < len(frames) else None
            if label is None:
                continue
            cx, cy = left + w / 2, top + h / 2
            if label[0] <= cx <= label[2] and label[1] <= cy <= label[3]:
                on_person += 1
                named += ident == person
                assert ident in (person, "unknown"), (
                    f"{cam} frame {frame}: {ident} instead of {person}"
                )
        assert on_person >= 0.8 * min(len(frames), 100) - 3, (cam, on_person)
        assert named >= 0.9 * on_person, (cam, named, on_person)
        names_by_cam[person] = summary["identities"][person]["cameras"]
    # who appeared where: each person on their own camera only, with time ranges
    for person in YTF:
        cams = names_by_cam[person]
        assert len(cams) == 1
        entry = next(iter(cams.values()))
        assert entry["frames"] > 0 and entry["time_ranges_s"][0][0] <= entry["time_ranges_s"][-1][1]
    assert summary["run"]["camera_frames"] == sum(min(len(l), 100) for _, l in clips)


@pytest.fixture(scope="module")
def hamilton_gallery(weights_dir, tmp_path_factory):
    pipe = FacePipeline(None, weights_dir)
    items = []
    for person in HAMILTON_PEOPLE:
        folder = require_shared("data", "identities", person)
        for photo in sorted(folder.iterdir()):
            image, _ = read_image(photo)
            det = pipe.detector.detect([image])[0]
            if len(det) == 1:
                items.append((person, image, det))  # detected once, not again when enrolled
    path = tmp_path_factory.mktemp("gallery") / "people.db"
    _enrol(pipe, path, items).close()
    return path


def test_hamilton_clip_names_lin_manuel_miranda(weights_dir, hamilton_gallery, tmp_path):
    video = require_shared("data", "videos", "fr_short_hamilton_clip.mp4")
    out = tmp_path / "ham"
    rc = main(
        [
            "track",
            str(video),
            "--gallery",
            str(hamilton_gallery),
            "--out",
            str(out),
            "--weights",
            str(weights_dir),
            "--quiet",
            "--max-frames",
            "160",
        ]
    )
    assert rc == 0
    rows = _read_csv(out / "fr_short_hamilton_clip.csv")
    assert all(len(r) == 12 for r in rows)
    frames_with_faces = {int(r[0]) for r in rows}
    assert len(frames_with_faces) > 120  # faces on most frames
    # Lin-Manuel Miranda sings alone on stage from about frame 100 (checked by eye on the clip)
    lin = [r for r in rows if 110 <= int(r[0]) <= 160]
    assert lin and sum(r[10] == "lin_manuel_miranda" for r in lin) >= 0.8 * len(lin)
    named = {r[10] for r in rows if not re.fullmatch(r"unknown(-[1-9][0-9]*)?", r[10])}
    assert named <= {"lin_manuel_miranda", "alex_lacamoire", "obama"}, named
    # final names (the default): every row of a track carries one label
    labels_per_track = {}
    for r in rows:
        labels_per_track.setdefault(r[1], set()).add(r[10])
    assert all(len(labels) == 1 for labels in labels_per_track.values()), labels_per_track
    summary = json.loads((out / "summary.json").read_text())
    assert "lin_manuel_miranda" in summary["identities"]
    assert all(re.fullmatch(r"unknown-[1-9][0-9]*", g) for g in summary.get("groups", {}))
    assert (out / "tracks.db").is_file() and (out / "report.html").is_file()
    assert summary["run"]["config"]["recognize_every"] == 5


def test_pedestrian_video_many_faces_at_once(weights_dir, tmp_path):
    video = require_shared("data", "videos", "fnp_video.mp4")
    pipe = FacePipeline(None, weights_dir, config=PipelineConfig(scale=1 / 3))
    rows = pipe.process([str(video)])[0]
    per_frame = {}
    for r in rows:
        per_frame.setdefault(r.frame, set()).add(r.track_id)
        assert (
            0 <= r.box_xyxy[0] < 1920 and 0 <= r.box_xyxy[1] < 1080
        )  # mapped back to input pixels
    assert max(len(v) for v in per_frame.values()) >= 3
    assert all(r.identity == "unknown" for r in rows)  # no gallery: nobody is named


def test_identity_evidence_resists_one_bad_frame():
    ids = TrackIdentities()
    for sim in (0.6, 0.55, 0.62):
        ids.add(0, 7, "alice", sim, True)
    ids.add(0, 7, "bob", 0.7, True)  # one confusing frame
    assert ids.identity(0, 7)[0] == "alice"
    ids.add(1, 3, "carol", 0.2, False)
    assert ids.identity(1, 3) == ("unknown", 0.2)
    ids.forget_dead(0, set())
    assert not ids.has(0, 7) and ids.has(1, 3)
    restored = TrackIdentities.from_json(json.loads(json.dumps(ids.to_json())))
    assert restored.identity(1, 3) == ids.identity(1, 3)


def test_appearance_links_a_new_track_to_a_recently_lost_named_one():
    ids = TrackIdentities(link_threshold=0.9, memory_frames=10)
    a = np.array([1.0, 0.0, 0.0])
    b = np.array([0.0, 1.0, 0.0])
    ids.add(0, 1, "alice", 0.6, True)
    ids.add_appearance(0, 1, a)
    ids.step = 5
    ids.forget_dead(0, set())  # alice's track is lost
    ids.add(0, 2, "x", 0.1, False)
    ids.add_appearance(0, 2, 0.99 * a + 0.05 * b)  # looks like alice, face not recognisable
    assert ids.identity(0, 2)[0] == "alice"
    ids.add_appearance(0, 3, b)  # looks like nobody lost
    assert ids.identity(0, 3)[0] == "unknown"
    ids.add(0, 4, "bob", 0.2, False)
    ids.step = 50  # beyond the memory: the lost track is forgotten
    ids.forget_dead(0, {2, 3, 4})
    ids.add_appearance(0, 4, a)
    assert ids.identity(0, 4)[0] == "unknown"
    again = TrackIdentities.from_json(json.loads(json.dumps(ids.to_json())))
    assert again.identity(0, 2) == ids.identity(0, 2)


def test_idnet_option_runs_in_the_job(weights_dir, ytf_setup, tmp_path):
    import jax

    from jaxface.models.idnet import IdNetConfig, init_idnet, save_idnet

    config = IdNetConfig()
    save_idnet(tmp_path / "idnet", init_idnet(config, jax.random.key(0)), config)
    gallery_path, _, clips = ytf_setup
    pipe = FacePipeline(
        gallery_path, weights_dir, config=PipelineConfig(idnet=str(tmp_path / "idnet"))
    )
    rows = pipe.process([str(clips[2][0]), str(clips[1][0])])
    assert rows[0] and rows[1]
    assert pipe.timings["idnet_s"] > 0
    assert {r.identity for r in rows[0]} <= {"Aishwarya_Rai", "unknown"}


def test_interrupted_run_resumes_to_the_same_result(weights_dir, ytf_setup, tmp_path, monkeypatch):
    gallery_path, _, clips = ytf_setup
    inputs = [str(clips[0][0]), str(clips[2][0])]
    args = [
        "track",
        *inputs,
        "--gallery",
        str(gallery_path),
        "--weights",
        str(weights_dir),
        "--quiet",
        "--checkpoint-every",
        "10",
        "--max-frames",
        "60",
    ]
    assert main([*args, "--out", str(tmp_path / "full")]) == 0

    from jaxface.job import sinks

    original = sinks.DirectorySink.write
    calls = {"n": 0}

    def interrupting_write(self, c, rows, frame=None, scale=1.0):
        calls["n"] += 1
        if calls["n"] == 2 * 35:  # camera writes of step 35
            raise KeyboardInterrupt
        return original(self, c, rows, frame, scale)

    monkeypatch.setattr(sinks.DirectorySink, "write", interrupting_write)
    assert main([*args, "--out", str(tmp_path / "part")]) == 130
    summary = json.loads((tmp_path / "part" / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    monkeypatch.setattr(sinks.DirectorySink, "write", original)
    assert main([*args, "--out", str(tmp_path / "part"), "--resume"]) == 0
    # camera names keep the person's folder: a clip folder called 5 or 0 says nothing on its own
    for name in ("Aaron_Guiel_5", "Aishwarya_Rai_0"):
        full = (tmp_path / "full" / f"{name}.csv").read_text()
        resumed = (tmp_path / "part" / f"{name}.csv").read_text()
        assert full == resumed, name
    assert json.loads((tmp_path / "part" / "summary.json").read_text())["status"] == "complete"


def test_fresh_run_discards_an_earlier_runs_checkpoint(tmp_path):
    from jaxface.job.sinks import DirectorySink
    from jaxface.rundir import CHECKPOINT_DIR, claim_outputs
    from jaxface.video import SourceInfo

    stale = tmp_path / CHECKPOINT_DIR
    stale.mkdir()
    (stale / "checkpoint.json").write_text("{}")
    # the earlier run's manifest lists it (else --force refuses)
    claim_outputs(tmp_path, [CHECKPOINT_DIR])
    sink = DirectorySink(tmp_path, force=True)  # without force a non-empty folder is refused
    info = SourceInfo("cam", "cam.mp4", "video", 25.0, 10, 4, 4)
    assert sink.begin([info], {}, resume=False) is None
    assert (
        not stale.exists()
    )  # an interrupted fresh run can never be resumed from the older checkpoint
    sink.finish("complete", {})


def test_bad_inputs_are_reported_and_the_rest_continue(weights_dir, ytf_setup, tmp_path):
    gallery_path, _, clips = ytf_setup
    corrupt = tmp_path / "corrupt.mp4"
    corrupt.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 20)
    empty_dir = tmp_path / "no_frames"
    empty_dir.mkdir()
    out = tmp_path / "out"
    rc = main(
        [
            "track",
            str(tmp_path / "missing.mp4"),
            str(corrupt),
            str(empty_dir),
            str(clips[2][0]),
            "--gallery",
            str(gallery_path),
            "--weights",
            str(weights_dir),
            "--out",
            str(out),
            "--quiet",
            "--max-frames",
            "20",
        ]
    )
    assert rc == 1
    summary = json.loads((out / "summary.json").read_text())
    errors = " ".join(e["error"] for e in summary["errors"])
    assert "missing.mp4" in errors and "corrupt.mp4" in errors and "no_frames" in errors
    assert summary["run"]["camera_frames"] == 20  # the good camera ran
    rows = _read_csv(out / "Aishwarya_Rai_0.csv")
    assert rows


def test_output_problems_give_clear_errors(weights_dir, ytf_setup, tmp_path, capsys, monkeypatch):
    gallery_path, _, clips = ytf_setup
    clip = str(clips[2][0])
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    base = ["track", clip, "--gallery", str(gallery_path), "--weights", str(weights_dir), "--quiet"]
    assert main([*base, "--out", str(a_file)]) == 2
    assert "is a file" in capsys.readouterr().err
    assert main([*base, "--out", "/proc/version/out"]) == 2
    assert "cannot write to output folder" in capsys.readouterr().err
    # a disk that fills up mid-run: the error is reported, the exit code says so, earlier rows stay on disk
    from jaxface.job import sinks

    original = sinks.DirectorySink.write
    calls = {"n": 0}

    def full_disk(self, c, rows, frame=None, scale=1.0):
        calls["n"] += 1
        if calls["n"] > 30:
            raise OSError(28, "No space left on device")
        return original(self, c, rows, frame, scale)

    monkeypatch.setattr(sinks.DirectorySink, "write", full_disk)
    out = tmp_path / "full_disk"
    assert main([*base, "--out", str(out), "--max-frames", "50", "--checkpoint-every", "10"]) == 1
    err = capsys.readouterr().err
    assert "No space left on device" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed"
    assert len(_read_csv(out / "Aishwarya_Rai_0.csv")) > 0


def test_gallery_of_another_recognizer_is_refused(weights_dir, ytf_setup, tmp_path, capsys):
    gallery_path, _, clips = ytf_setup
    rc = main(
        [
            "track",
            str(clips[2][0]),
            "--gallery",
            str(gallery_path),
            "--weights",
            str(weights_dir),
            "--recognizer",
            "mobilefacenet_xiaoccer",
            "--out",
            str(tmp_path / "o"),
            "--quiet",
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err
    assert "mobilefacenet_xiaoccer" in err or "xiaoccer" in err


def test_detect_every_carries_tracks_by_prediction_and_video_output(
    weights_dir, ytf_setup, tmp_path
):
    gallery_path, _, clips = ytf_setup
    out = tmp_path / "every2"
    rc = main(
        [
            "track",
            str(clips[2][0]),
            "--gallery",
            str(gallery_path),
            "--weights",
            str(weights_dir),
            "--quiet",
            "--out",
            str(out),
            "--detect-every",
            "2",
            "--max-frames",
            "30",
            "--video",
        ]
    )
    assert rc == 0
    rows = _read_csv(out / "Aishwarya_Rai_0.csv")
    predicted = [r for r in rows if float(r[6]) == -1.0]
    detected = [r for r in rows if float(r[6]) > 0]
    assert predicted and detected
    assert all(
        int(r[0]) % 2 == 0 for r in predicted
    )  # frames 2, 4, ... (steps 1, 3, ...) skip the detector
    assert {r[10] for r in rows} <= {"Aishwarya_Rai", "unknown"}
    cap = cv2.VideoCapture(str(out / "Aishwarya_Rai_0.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 30
