"""The run folder, the gallery and the photo folders are untrusted input (the issue's items 4, 5, 8, 10 and 11):

* 4: 'unknown' and every group label 'unknown-<k>' are reserved person names (enrolment, the Gallery API), and a
  gallery an older jaxface let such a name into is refused for runs (listing and removing still work);
* 5: SQLite files are opened through one correct ``file:`` URI (jaxface._sqlite.sqlite_uri): '#', '%41', '?', spaces
  and non-ASCII in a run folder or gallery path open that file and make no other;
* 8: a stored thumbnail is decoded only after its JPEG header was read and found to declare a thumbnail's size;
* 10: ``enroll --from-run`` changes the gallery all or nothing, naming the face that was bad;
* 11: control and format characters are shown escaped on the terminal, in CSVs and on the report page, and kept
  exactly in summary.json.

The runs are real: a YouTube Faces clip of the shared data, tracked by the converted weights.
"""

import ast
import contextlib
import hashlib
import io
import json
import os
import shutil
import sqlite3
import struct
import tempfile
import unicodedata
from pathlib import Path

import numpy as np
import pytest
from conftest import copy_frames, youtube_clip
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxface import batch
from jaxface._sqlite import sqlite_uri
from jaxface._text import displayable, spreadsheet_safe
from jaxface.cli import main
from jaxface.gallery import GROUP_PREFIX, Gallery, GalleryError, check_name, reserved_name

# a person's folder name with a right-to-left override and a terminal colour sequence in it
HOSTILE_PERSON = "Ai\u202esh\x1b[31mR"
# a path part with every character a SQLite URI built by string formatting gets wrong
URI_NAME = "run#1 %41?é&mode=ro"
HIDDEN = ("Cc", "Cf", "Zl", "Zp", "Cs")
IDENTITY = {
    "recognizer": "mobilefacenet",
    "variant": "foamliu-112x112-128d",
    "embedding_size": 8,
    "weights_sha256": "a" * 64,
}


def _cli(*args) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in args])
    return rc, out.getvalue(), err.getvalue()


def _tree(root: Path) -> dict[str, str]:
    """Every file and folder under ``root`` (a file with its sha256)."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        if p.is_file()
        else "dir"
        for p in sorted(root.rglob("*"))
    }


def _raw_hidden(text: str) -> list[str]:
    return [f"U+{ord(c):04X}" for c in text if unicodedata.category(c) in HIDDEN and c not in "\n"]


# ---- real data: a clip, a gallery with a hostile name, a run with groups, a run with that name ----------------------
@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("untrusted")


@pytest.fixture(scope="module")
def clip(root):
    """16 frames of Aishwarya_Rai's first YouTube Faces clip, in a camera folder whose name holds U+2066, U+2028 and
    U+0085 (the camera's path is shown on the report page)."""
    return Path(copy_frames(youtube_clip("Aishwarya_Rai"), root / "cam\u2066\u2028\x85x", 16))


@pytest.fixture(scope="module")
def people(root, clip):
    """Three frames of the clip as HOSTILE_PERSON's photos."""
    folder = root / "people" / HOSTILE_PERSON
    folder.mkdir(parents=True)
    for frame in sorted(clip.iterdir())[0:9:3]:
        shutil.copyfile(frame, folder / frame.name)
    return folder.parent


@pytest.fixture(scope="module")
def enrolled(weights_dir, root, people):
    """(gallery path, what enroll printed on stdout, on stderr)."""
    gallery = root / "gallery.db"
    rc, out, err = _cli("enroll", people, "--gallery", gallery, "--weights", weights_dir)
    assert rc == 0, err
    return gallery, out, err


@pytest.fixture(scope="module")
def group_run(weights_dir, root, clip):
    """A finished run without gallery: her track is the group unknown-1, recognised every 2 frames."""
    out = root / "group_run"
    rc, _, err = _cli(
        "track", clip, "--out", out, "--weights", weights_dir, "--recognize-every", 2, "--quiet"
    )
    assert rc == 0, err
    return out


@pytest.fixture(scope="module")
def named_run(weights_dir, root, clip, enrolled):
    out = root / "named_run"
    rc, _, err = _cli(
        "track", clip, "--gallery", enrolled[0], "--out", out, "--weights", weights_dir, "--quiet"
    )
    assert rc == 0, err
    return out


def _copy(run: Path, to: Path) -> Path:
    shutil.copytree(run, to)
    return to


# ---- item 5: SQLite URIs -------------------------------------------------------------------------------------------
NAME_CHARS = st.sampled_from(
    list("#%?&=;:+ ab41AZé中\u202e\t") + ["%41", "%2F", "file:", "?mode=ro", "#x"]
)


@settings(max_examples=60, deadline=None)
@given(parts=st.lists(NAME_CHARS, min_size=1, max_size=6), relative=st.booleans())
def test_sqlite_uri_opens_exactly_the_named_file(parts, relative):
    name = "".join(parts)
    if name in (".", ".."):
        return
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / name  # the name as a folder and as the file inside it
        folder.mkdir()
        path = folder / (name + ".db")
        before = os.getcwd()
        os.chdir(tmp)
        try:
            where = Path(name) / (name + ".db") if relative else path
            with pytest.raises(sqlite3.OperationalError):  # read-only and read-write never create
                sqlite3.connect(sqlite_uri(where, "ro"), uri=True).execute("SELECT 1 FROM x")
            with pytest.raises(sqlite3.OperationalError):
                sqlite3.connect(sqlite_uri(where, "rw"), uri=True).execute("SELECT 1 FROM x")
            assert _tree(Path(tmp)) == {name: "dir"}
            db = sqlite3.connect(sqlite_uri(where, "rwc"), uri=True)
            with db:
                db.execute("CREATE TABLE x (v)")
                db.execute("INSERT INTO x VALUES (?)", (name,))
            db.close()
            assert sorted(_tree(Path(tmp))) == sorted([name, f"{name}/{name}.db"])
            db = sqlite3.connect(sqlite_uri(where, "ro"), uri=True)
            assert db.execute("SELECT v FROM x").fetchall() == [(name,)]
            with pytest.raises(sqlite3.OperationalError, match="readonly"):
                db.execute("INSERT INTO x VALUES (1)")
            db.close()
        finally:
            os.chdir(before)


def test_sqlite_uri_keeps_undecodable_bytes_and_refuses_what_cannot_be_a_file(tmp_path):
    # a file name that is not UTF-8 (a surrogate escape in Python)
    name = os.fsdecode(b"bad\xff#.db")
    db = sqlite3.connect(sqlite_uri(tmp_path / name, "rwc"), uri=True)
    db.execute("CREATE TABLE x (v)")
    db.close()
    assert os.listdir(os.fsencode(tmp_path)) == [b"bad\xff#.db"]
    assert sqlite_uri(tmp_path / "a", "ro", immutable="1").endswith("?mode=ro&immutable=1")
    with pytest.raises(ValueError, match="mode"):
        sqlite_uri(tmp_path / "a", "rwx")
    with pytest.raises(ValueError, match="NUL"):
        sqlite_uri(tmp_path / "a\x00b", "ro")


def test_every_sqlite_connect_in_jaxface_goes_through_sqlite_uri():
    """No URI built by string formatting (and no plain connect: SQLite takes a name starting 'file:' as a URI)."""
    package = Path(__file__).resolve().parents[2] / "jaxface"
    calls = {}
    for source in sorted(package.rglob("*.py")):
        for node in ast.walk(ast.parse(source.read_text(encoding="utf-8"))):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr == "connect"
                and isinstance(node.func.value, ast.Name)
                and node.func.value.id == "sqlite3"
            ):
                first = node.args[0] if node.args else None
                uses = (
                    isinstance(first, ast.Call)
                    and getattr(first.func, "id", None) == "sqlite_uri"
                    and any(k.arg == "uri" for k in node.keywords)
                )
                calls[f"{source.relative_to(package)}:{node.lineno}"] = uses
    # the track store (2), the gallery (2), the segment merge, the report
    assert len(calls) >= 5, calls
    assert all(calls.values()), [where for where, ok in calls.items() if not ok]
    assert any(w.startswith("batch/report_data.py") for w in calls)


def test_a_run_folder_named_with_uri_characters_gets_its_batch_pass(
    weights_dir, clip, tmp_path, monkeypatch
):
    parent = tmp_path / "work"
    parent.mkdir()
    monkeypatch.chdir(parent)
    rc, _, err = _cli("track", clip, "--out", URI_NAME, "--weights", weights_dir, "--quiet")
    assert rc == 0, err
    made = _tree(parent)
    assert {k.split("/")[0] for k in made} == {URI_NAME}, sorted(made)  # no 'run' beside it
    out = parent / URI_NAME
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["batch"]["names"] == "final"
    assert summary["groups"] and (out / "report.html").is_file()
    # relabel and the report read this folder's store, and change nothing beside it
    before = _tree(parent)
    assert _cli("relabel", URI_NAME, "--no-gallery", "--quiet")[0] == 0
    after = _tree(parent)
    assert set(after) == set(before)
    assert after[f"{URI_NAME}/tracks.db"] != before[f"{URI_NAME}/tracks.db"]  # a new batch id


def test_relabel_of_r41_changes_r41_not_its_sibling_rA(group_run, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _copy(group_run, tmp_path / "rA")
    _copy(group_run, tmp_path / "r%41")
    sibling = _tree(tmp_path / "rA")
    before = _tree(tmp_path / "r%41")
    rc, _, err = _cli("relabel", "r%41", "--no-gallery", "--quiet")
    assert rc == 0, err
    assert _tree(tmp_path / "rA") == sibling
    assert _tree(tmp_path / "r%41")["tracks.db"] != before["tracks.db"]
    assert sorted(os.listdir(tmp_path)) == ["r%41", "rA"]


def test_a_gallery_named_with_uri_characters_opens_after_enrolment(
    weights_dir, people, tmp_path, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    name = "new#1 %41?é.db"
    rc, _, err = _cli("enroll", people, "--gallery", name, "--weights", weights_dir)
    assert rc == 0, err
    assert os.listdir(tmp_path) == [name]
    rc, out, err = _cli("enroll", "--list", "--gallery", name)
    assert rc == 0 and "1 people, 3 photos" in out, err
    with Gallery.open(name) as g:
        assert g.people() == [(HOSTILE_PERSON, 3)]
    assert os.listdir(tmp_path) == [name]


# ---- item 4: group labels are not names ----------------------------------------------------------------------------
def _spelled(text: str, upper: list[bool]) -> str:
    return "".join(c.upper() if u else c for c, u in zip(text, upper + [False] * len(text)))


@settings(max_examples=200, deadline=None)
@given(
    k=st.integers(0, 10**9),
    zeros=st.integers(0, 2),
    upper=st.lists(st.booleans(), max_size=20),
    pad=st.sampled_from(["", " ", "\t", "  "]),
    hidden=st.sampled_from(["", "\u200b", "\u202e", "\u2066"]),
    dash=st.sampled_from(["-", "\u2010", "\u2212", "\uff0d"]),
    wide=st.booleans(),
)
def test_every_spelling_of_a_group_label_is_reserved(k, zeros, upper, pad, hidden, dash, wide):
    digits = "0" * zeros + str(k)
    if wide:  # full-width digits look the same
        digits = "".join(chr(0xFF10 + int(d)) for d in digits)
    name = pad + _spelled("unknown", upper) + hidden + dash + digits + pad
    assert reserved_name(name)
    with pytest.raises(GalleryError, match="reserved") as info:
        check_name(name)
    assert repr(name.strip()) in str(info.value)
    assert reserved_name(_spelled("unknown", upper))


@settings(max_examples=200, deadline=None)
@given(
    k=st.integers(1, 10**6),
    suffix=st.text(st.characters(categories=["Lu", "Ll"]), min_size=1, max_size=3),
    name=st.text(st.characters(categories=["Lu", "Ll", "Nd", "Zs"]), min_size=1, max_size=20),
)
def test_other_names_are_not_reserved(k, suffix, name):
    assert not reserved_name(f"unknown-{k}{suffix}")
    assert not reserved_name(f"{suffix}unknown-{k}")
    assert not reserved_name(f"unknown {k}") and not reserved_name("unknowns")
    if name.strip() and not name.strip().casefold().startswith("unknown"):
        assert not reserved_name(name) and check_name(name) == name.strip()


def test_the_group_labels_of_a_run_are_what_the_gallery_reserves(tmp_path):
    assert GROUP_PREFIX == batch.GROUP_PREFIX and batch.UNKNOWN == "unknown"
    with Gallery.create(tmp_path / "g.db", IDENTITY) as g:
        for k in (1, 2, 17, 100):
            with pytest.raises(GalleryError, match=f"'{batch.GROUP_PREFIX}{k}' is reserved"):
                g.add_photo(f"{batch.GROUP_PREFIX}{k}", np.eye(8)[0], "x.jpg")
        with pytest.raises(GalleryError, match="reserved"):
            g.add_photo("UNKNOWN-3", np.eye(8)[0], "x.jpg")
        assert g.add_photo("unknown-3b", np.eye(8)[0], "x.jpg")
        assert g.people() == [("unknown-3b", 1)]


def test_enroll_from_run_refuses_a_group_label_as_the_name(group_run, tmp_path):
    gallery = tmp_path / "g.db"
    for name in ("unknown-1", "Unknown-2", " unknown-7 "):
        rc, out, err = _cli(
            "enroll",
            "--from-run",
            group_run,
            "--group",
            "unknown-1",
            "--name",
            name,
            "--gallery",
            gallery,
        )
        assert rc == 2, (name, out, err)
        assert repr(name.strip()) in err and "reserved" in err, err
        assert not gallery.exists()


def test_a_photo_folder_named_like_a_group_is_skipped(weights_dir, clip, tmp_path):
    frames = sorted(clip.iterdir())
    people = tmp_path / "people"
    for name, frame in (
        ("unknown-1", frames[0]),
        ("Rai", frames[3]),
        ("UNKNOWN-2\u2066", frames[6]),
        (os.fsdecode(b"bad\xff"), frames[9]),  # not UTF-8: SQLite could not store the name
    ):
        (people / name).mkdir(parents=True)
        shutil.copyfile(frame, people / name / frame.name)
    gallery = tmp_path / "g.db"
    rc, out, err = _cli("enroll", people, "--gallery", gallery, "--weights", weights_dir)
    # as for the other skipped folders: the rest is enrolled, the skips are warnings
    assert rc == 0, err
    assert "warning: skipped" in err and "'unknown-1' is reserved" in err
    assert "'UNKNOWN-2\\u2066' is reserved" in err  # named, and escaped
    assert "'bad\\udcff' is not text" in err
    with Gallery.open(gallery) as g:
        assert g.people() == [("Rai", 1)]
    only = tmp_path / "only"
    (only / "Unknown-5").mkdir(parents=True)
    shutil.copyfile(frames[0], only / "Unknown-5" / "a.jpg")
    rc, out, err = _cli("enroll", only, "--gallery", tmp_path / "g2.db", "--weights", weights_dir)
    assert rc == 1 and "'Unknown-5' is reserved" in err and "nothing was enrolled" in err


def test_a_gallery_holding_a_group_label_from_an_older_jaxface_is_refused_for_runs(
    weights_dir, enrolled, group_run, clip, tmp_path
):
    old = tmp_path / "old.db"
    shutil.copyfile(enrolled[0], old)
    with sqlite3.connect(old) as db:  # what an older jaxface's add_photo let through
        db.execute("INSERT INTO people(name, created_at) VALUES ('unknown-1', 'then')")
        db.execute(
            "INSERT INTO photos(person_id, source, sha256, embedding, added_at) SELECT "
            "(SELECT id FROM people WHERE name = 'unknown-1'), 'old.jpg', 'old', embedding, 'then' "
            "FROM photos LIMIT 1"
        )
    db.close()
    with pytest.raises(GalleryError, match=r"reserved name \('unknown-1'.*--remove"):
        Gallery.open(old)
    rc, _, err = _cli(
        "track", clip, "--gallery", old, "--out", tmp_path / "run", "--weights", weights_dir
    )
    assert rc == 2 and "'unknown-1'" in err and "reserved" in err, err
    assert not (tmp_path / "run" / "summary.json").exists()
    run = _copy(group_run, tmp_path / "run2")
    rc, _, err = _cli("relabel", run, "--gallery", old)
    assert rc == 2 and "'unknown-1'" in err, err
    rc, _, err = _cli(
        "enroll", "--from-run", run, "--group", "unknown-1", "--name", "rai", "--gallery", old
    )
    assert rc == 2 and "'unknown-1'" in err, err
    rc, out, err = _cli("enroll", "--list", "--gallery", old)
    assert rc == 0 and "unknown-1: 1 photo(s) (reserved name" in out, err
    rc, out, err = _cli("enroll", "--remove", "unknown-1", "--gallery", old)
    assert rc == 0 and "removed unknown-1: 1 photo(s)" in out, err
    with Gallery.open(old) as g:
        assert g.people() == [(HOSTILE_PERSON, 3)]


# ---- item 10: enrolling from a run is one transaction --------------------------------------------------------------
def _best_faces(run: Path, group: str) -> list[tuple]:
    db = sqlite3.connect(run / "tracks.db")
    rows = db.execute(
        "SELECT r.rowid, r.camera, r.track_id, r.frame, r.quality FROM recognitions r JOIN tracks t ON "
        "t.camera = r.camera AND t.track_id = r.track_id WHERE t.identity = ? ORDER BY r.quality DESC",
        (group,),
    ).fetchall()
    db.close()
    return rows


def _gallery_rows(path: Path) -> list:
    db = sqlite3.connect(path)
    rows = db.execute(
        "SELECT name, source, sha256 FROM photos JOIN people ON people.id = person_id"
    ).fetchall()
    db.close()
    return sorted(rows)


@pytest.mark.parametrize(
    "damage", ["nan", "short", "text"], ids=["non-finite", "wrong-size", "not-bytes"]
)
def test_enroll_from_run_adds_nothing_when_one_face_is_bad(damage, group_run, enrolled, tmp_path):
    run = _copy(group_run, tmp_path / "run")
    faces = _best_faces(run, "unknown-1")
    assert len(faces) >= 5, faces  # the 5 best are enrolled; the third of them is damaged
    rowid, cam, tid, frame, _ = faces[2]
    bad = {
        "nan": np.full(128, np.nan, "<f4").tobytes(),
        "short": b"\x00" * 7,
        "text": "not an embedding",
    }[damage]
    with sqlite3.connect(run / "tracks.db") as db:
        db.execute("UPDATE recognitions SET embedding = ? WHERE rowid = ?", (bad, rowid))
    db.close()
    gallery = tmp_path / "g.db"
    shutil.copyfile(enrolled[0], gallery)
    before, rows = gallery.read_bytes(), _gallery_rows(gallery)
    args = ("enroll", "--from-run", run, "--group", "unknown-1", "--name", "rai", "--gallery")
    rc, out, err = _cli(*args, gallery)
    assert rc == 2, (out, err)
    assert f"face 3 of 5 to enrol (camera {cam!r}, track {tid}, frame {frame})" in err, err
    assert "nothing was added" in err
    assert gallery.read_bytes() == before and _gallery_rows(gallery) == rows
    fresh = tmp_path / "new.db"  # a gallery the command would have made is not left behind
    rc, _, err = _cli(*args, fresh)
    assert rc == 2 and not fresh.exists(), err


def test_enroll_from_run_then_relabel_names_the_group(group_run, tmp_path):
    run = _copy(group_run, tmp_path / "run")
    gallery = tmp_path / "g.db"  # made for the run's recogniser
    args = (
        "enroll",
        "--from-run",
        run,
        "--group",
        "unknown-1",
        "--name",
        "rai",
        "--gallery",
        gallery,
    )
    rc, out, err = _cli(*args)
    assert rc == 0 and "enrolled 5 face(s) of unknown-1" in out, err
    rc, out, err = _cli(*args)  # again: already there, nothing added twice
    assert rc == 0 and "enrolled 0 face(s)" in out and "5 already there" in out, err
    with Gallery.open(gallery) as g:
        assert g.people() == [("rai", 5)]
    assert _cli("relabel", run, "--gallery", gallery, "--quiet")[0] == 0
    summary = json.loads((run / "summary.json").read_text())
    assert "rai" in summary["identities"] and "unknown-1" not in summary["groups"]


@settings(max_examples=40, deadline=None)
@given(
    plan=st.lists(
        st.tuples(st.sampled_from(["Ann", "Bob", "unknown-2", "Cy"]), st.booleans()),
        min_size=1,
        max_size=8,
    )
)
def test_a_gallery_transaction_changes_all_or_nothing(plan):
    with tempfile.TemporaryDirectory() as tmp:
        with Gallery.create(Path(tmp) / "g.db", IDENTITY) as g:
            g.add_photo("Ann", np.eye(8)[0], "first.jpg", "first")
            before = g.photos()
            good = all(ok and name != "unknown-2" for name, ok in plan)
            try:
                with g.transaction():
                    for k, (name, ok) in enumerate(plan):
                        emb = np.eye(8)[k % 8] if ok else np.full(8, np.nan)
                        g.add_photo(name, emb, f"{k}.jpg", f"sha{k}")
            except GalleryError:
                assert not good
                assert g.photos() == before
            else:
                assert good and len(g.photos()) == len(before) + len(plan)
            with pytest.raises(GalleryError, match="already open"), g.transaction():
                with g.transaction():
                    pass
        with Gallery.open(Path(tmp) / "g.db") as g:  # what was committed is on disk
            assert len(g.photos()) == (len(before) + len(plan) if good else len(before))


# ---- item 8: thumbnails are size-checked before they are decoded ---------------------------------------------------
def _segment(marker: int, payload: bytes) -> bytes:
    return b"\xff" + bytes([marker]) + struct.pack(">H", len(payload) + 2) + payload


def tiny_jpeg(width: int, height: int, components: int = 3, scan_bytes: int = 1800) -> bytes:
    """A baseline JPEG built by hand: one quantisation table, a frame header declaring ``width`` x ``height``, a
    one-code Huffman table each for DC and AC (every block: DC difference 0, end of block) and ``scan_bytes`` of
    scan data: a decoder takes it, and fills what the scan lacks."""
    one_code = b"\x01" + b"\x00" * 15 + b"\x00"  # one code of length 1, for symbol 0
    return (
        b"\xff\xd8"
        + _segment(0xDB, b"\x00" + b"\x01" * 64)
        + _segment(
            0xC0,
            b"\x08"
            + struct.pack(">HHB", height, width, components)
            + b"".join(bytes([c + 1, 0x11, 0]) for c in range(components)),
        )
        + _segment(0xC4, b"\x00" + one_code)
        + _segment(0xC4, b"\x10" + one_code)
        + _segment(
            0xDA,
            bytes([components])
            + b"".join(bytes([c + 1, 0]) for c in range(components))
            + b"\x00\x3f\x00",
        )
        + b"\x00" * scan_bytes
        + b"\xff\xd9"
    )


@pytest.fixture
def guarded_decoder(monkeypatch):
    """cv2.imdecode, failing the test when it is handed data whose header declares more than a thumbnail."""
    import cv2

    from jaxface.batch.report import MAX_THUMB_PIXELS
    from jaxface.images import image_header

    real = cv2.imdecode

    def imdecode(buf, flags):
        header = image_header(bytes(np.asarray(buf, np.uint8)))
        if header is not None and header.width * header.height > MAX_THUMB_PIXELS:
            pytest.fail(f"decoded a thumbnail declaring {header.width} x {header.height} pixels")
        return real(buf, flags)

    monkeypatch.setattr(cv2, "imdecode", imdecode)


def test_the_hand_made_jpeg_is_one_a_decoder_takes():
    import cv2

    from jaxface.images import image_header

    data = tiny_jpeg(64, 48)
    assert image_header(data)[:3] == ("JPEG", 64, 48)
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (48, 64, 3)
    bomb = tiny_jpeg(23000, 23000)
    assert len(bomb) < 2048 and image_header(bomb)[:3] == ("JPEG", 23000, 23000)


def test_the_thumbnail_cap_fits_what_jaxface_writes():
    from jaxface.batch.report import MAX_THUMB_PIXELS
    from jaxface.trackstore import THUMBNAIL_SIZE

    assert THUMBNAIL_SIZE**2 <= MAX_THUMB_PIXELS <= (4 * THUMBNAIL_SIZE) ** 2


@settings(max_examples=60, deadline=None)
@given(width=st.integers(0, 65535), height=st.integers(0, 65535))
def test_thumbnail_problem_refuses_every_oversized_header_before_decoding(width, height):
    import cv2

    from jaxface.batch import report

    calls = []
    real = cv2.imdecode
    try:
        cv2.imdecode = lambda buf, flags: calls.append(1) or real(buf, flags)
        data = tiny_jpeg(width, height, components=1, scan_bytes=64)
        # what the batch pass may call before its own decode
        header_why = report.thumbnail_header_problem(data)
        assert calls == []
        why = report.thumbnail_problem(data)
    finally:
        cv2.imdecode = real
    if 1 <= width * height <= report.MAX_THUMB_PIXELS:
        assert header_why is None and calls == [1]  # decoded, once
        # libjpeg's own limit is 65500 px a side
        assert why == (None if max(width, height) <= 65500 else "not decodable JPEG data")
    else:
        assert why == header_why and f"{width} x {height}" in why and calls == []


def test_report_leaves_out_a_thumbnail_declaring_23000_by_23000(
    group_run, tmp_path, guarded_decoder, capsys
):
    from jaxface.batch.report import write_report

    # the run folder's name holds a terminal title sequence and U+202E: the warning shows them escaped
    run = _copy(group_run, tmp_path / "run\x1b]0;owned\x07\u202e")
    bomb = tiny_jpeg(23000, 23000)
    with sqlite3.connect(run / "tracks.db") as db:
        (first,) = db.execute(
            "SELECT rowid FROM thumbnails ORDER BY rank, rowid LIMIT 1"
        ).fetchone()
        db.execute("UPDATE thumbnails SET jpeg = ? WHERE rowid = ?", (bomb, first))
        kept = db.execute("SELECT COUNT(*) FROM thumbnails").fetchone()[0] - 1
    db.close()
    assert kept >= 1
    problems: list[str] = []
    page = write_report(run, problems=problems).read_text(encoding="utf-8")
    assert any("23000 x 23000" in p and "left out" in p for p in problems), problems
    assert "23000 x 23000" in page
    assert page.count("data:image/jpeg;base64,") == kept  # the good crops are still shown
    err = capsys.readouterr().err
    assert "warning: report: " in err and "run\\x1b]0;owned\\x07\\u202e" in err, err
    assert not _raw_hidden(err)


# ---- item 11: what a person reads shows hidden characters escaped --------------------------------------------------
@settings(max_examples=300, deadline=None)
@given(st.text())
def test_displayable_shows_every_hidden_character(text):
    shown = displayable(text)
    assert not [c for c in shown if unicodedata.category(c) in HIDDEN]
    shown.encode("utf-8")  # lone surrogates are escaped, so it can be printed
    if not [c for c in text if unicodedata.category(c) in HIDDEN]:
        assert shown == text
    if "\\" not in text and '"' not in text:
        assert ast.literal_eval(f'"{shown}"') == text  # the escapes are Python's: nothing is lost


@settings(max_examples=200, deadline=None)
@given(st.text())
def test_spreadsheet_cells_show_format_characters_escaped(text):
    cell = spreadsheet_safe(text)
    assert not [c for c in cell if unicodedata.category(c) in HIDDEN and c not in "\t\n\r"]
    cell.encode("utf-8")
    assert not cell.lstrip().startswith(("=", "+", "-", "@"))


def test_enroll_and_list_print_hostile_names_escaped(enrolled):
    gallery, out, err = enrolled
    assert f"enrolled {displayable(HOSTILE_PERSON)}: 3 photo(s) (new)" in out
    assert "Ai\\u202esh\\x1b[31mR" in out
    rc, listed, err2 = _cli("enroll", "--list", "--gallery", gallery)
    assert rc == 0 and "  Ai\\u202esh\\x1b[31mR: 3 photo(s)" in listed, err2
    for text in (out, err, listed, err2):
        assert not _raw_hidden(text), (_raw_hidden(text), text)


def test_csv_and_report_show_escapes_summary_json_keeps_the_name(named_run, clip):
    summary = json.loads((named_run / "summary.json").read_text())
    (info,) = summary["cameras"].values()
    text = (named_run / info["csv"]).read_text(encoding="utf-8")
    names = {line.split(",")[10] for line in text.splitlines()}
    # ESC as a space (as every C0 control), U+202E escaped
    assert "Ai\\u202esh [31mR" in names, names
    assert not _raw_hidden(text)
    assert HOSTILE_PERSON in summary["identities"]  # JSON is exact: the name as enrolled
    assert any(info["path"] == str(clip) for info in summary["cameras"].values())
    page = (named_run / "report.html").read_text(encoding="utf-8")
    assert not _raw_hidden(page), _raw_hidden(page)
    # C0 controls as U+FFFD (as before), format characters escaped
    assert "Ai\\u202esh\ufffd[31mR" in page
    assert "cam\\u2066\\u2028\\x85x" in page  # the camera's path
