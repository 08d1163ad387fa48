"""Photos and the photo commands under hostile input (issue 10: images, draw, commands, thresholds).

Every hostile input is crafted here at run time in tmp_path: PNG/JPEG headers declaring absurd sizes with tiny data,
a large uniform JPEG, damaged galleries made with sqlite3, colliding file names. Commands run in-process through
``main(argv)``; the photos they detect on are letterboxed to 320x320 so one compiled canvas serves the module.
"""

import json
import os
import shutil
import sqlite3
import struct
import subprocess
import sys
import zlib

import cv2
import numpy as np
import pytest
from conftest import require_shared

from jaxface._text import spreadsheet_safe
from jaxface.cli import main
from jaxface.commands.common import unique_output_names
from jaxface.gallery import Gallery, GalleryError
from jaxface.images import (
    MAX_DECODE_PIXELS,
    ImageError,
    image_header,
    load_photo,
    read_image,
)

SIZE = 320


# ---- crafted files ---------------------------------------------------------------------------------------------
def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_bomb(path, width=30000, height=30000):
    """A PNG whose IHDR declares width x height RGB but whose IDAT holds a tiny zlib stream (one row of zeros)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\x00" * (1 + 3 * min(width, 4096)), 9)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + png_chunk(b"IHDR", ihdr)
        + png_chunk(b"IDAT", idat)
        + png_chunk(b"IEND", b"")
    )
    return path


def jpeg_declaring(path, width, height):
    """A real 64x64 JPEG whose frame header (SOF0) is patched to declare width x height."""
    ok, buf = cv2.imencode(".jpg", np.full((64, 64, 3), 128, np.uint8))
    data = bytearray(buf.tobytes())
    i = 2
    while data[i + 1] != 0xC0:
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    data[i + 5 : i + 7] = height.to_bytes(2, "big")
    data[i + 7 : i + 9] = width.to_bytes(2, "big")
    path.write_bytes(bytes(data))
    return path


def letterbox(src, dst, size=SIZE):
    image = cv2.imread(str(src), cv2.IMREAD_COLOR)
    scale = size / max(image.shape[:2])
    image = cv2.resize(
        image,
        (round(image.shape[1] * scale), round(image.shape[0] * scale)),
        interpolation=cv2.INTER_AREA,
    )
    canvas = np.zeros((size, size, 3), np.uint8)
    canvas[: image.shape[0], : image.shape[1]] = image
    dst.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(dst), canvas)
    return dst


def run_cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# ---- images: header first, bounded decode ----------------------------------------------------------------------
def test_png_bomb_is_refused_from_its_header(tmp_path):
    bomb = png_bomb(tmp_path / "bomb.png")
    assert bomb.stat().st_size < 1000
    assert image_header(np.fromfile(bomb, np.uint8))[:3] == ("PNG", 30000, 30000)
    with pytest.raises(ImageError) as info:
        read_image(bomb)
    message = str(info.value)
    assert str(bomb) in message and "30000x30000" in message and "refused" in message
    assert f"{MAX_DECODE_PIXELS / 1e6:.0f} megapixels" in message  # what was expected


def test_jpeg_declaring_absurd_size_is_refused(tmp_path):
    huge = jpeg_declaring(tmp_path / "huge.jpg", 60000, 60000)
    with pytest.raises(ImageError, match=r"60000x60000 = 3600 megapixels.*refused"):
        load_photo(huge)
    # a header that declares a zero size
    with pytest.raises(ImageError, match="zero size"):
        load_photo(jpeg_declaring(tmp_path / "zero.jpg", 0, 64))


@pytest.mark.parametrize("ext", [".jpg", ".png", ".bmp", ".webp", ".tif", ".ppm", ".pgm"])
def test_header_size_matches_decoded_size(tmp_path, ext):
    image = np.random.default_rng(0).integers(0, 255, (37, 53, 3), np.uint8)
    if ext == ".pgm":
        image = image[:, :, 0]
    path = tmp_path / f"x{ext}"
    assert cv2.imwrite(str(path), image)
    header = image_header(np.fromfile(path, np.uint8))
    decoded = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert (header.height, header.width) == decoded.shape[:2]
    got, note = read_image(path)  # unchanged below the bound: the same pixels as before
    expected = decoded if decoded.ndim == 3 else np.repeat(decoded[:, :, None], 3, axis=2)
    np.testing.assert_array_equal(got, expected)
    assert (note is None) == (ext != ".pgm")


def test_unknown_format_and_truncated_header_are_named(tmp_path):
    odd = tmp_path / "odd.jpg"
    odd.write_bytes(b"GIF8 this is not any image format at all")
    with pytest.raises(ImageError, match=r"odd.jpg: not a readable image: expected a PNG, JPEG"):
        read_image(odd)
    cut = tmp_path / "cut.png"
    cut.write_bytes(png_bomb(tmp_path / "b.png").read_bytes()[:20])  # IHDR cut short
    with pytest.raises(ImageError, match="cut.png"):
        read_image(cut)


def test_directory_and_unreadable_file_are_image_errors(tmp_path, monkeypatch):
    folder = tmp_path / "looks_like.jpg"
    folder.mkdir()
    with pytest.raises(ImageError, match="is a directory, expected an image file"):
        read_image(folder)
    photo = tmp_path / "locked.png"
    cv2.imwrite(str(photo), np.zeros((8, 8, 3), np.uint8))

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    # root ignores file modes, so the refusal of the OS is simulated where the file is opened
    monkeypatch.setattr(np, "fromfile", denied)
    with pytest.raises(ImageError, match=r"locked.png: cannot read the file \(Permission denied\)"):
        read_image(photo)


def test_large_photo_is_downscaled_with_a_note(tmp_path):
    rng = np.random.default_rng(1)
    image = rng.integers(0, 255, (600, 900, 3), np.uint8)
    for ext in (".jpg", ".png"):
        cv2.imwrite(str(tmp_path / f"big{ext}"), image)
    for ext in (".jpg", ".png"):
        photo = load_photo(tmp_path / f"big{ext}", max_pixels=100_000)
        h, w = photo.image.shape[:2]
        assert h * w <= 100_000 and photo.original_hw == (600, 900)
        assert abs(w / h - 1.5) < 0.02  # aspect ratio kept
        assert "downscaled from 900x600" in photo.note
        sx, sy = photo.to_original
        assert sx == pytest.approx(900 / w) and sy == pytest.approx(600 / h)
        # the same size from JPEG (scaled decode) and PNG (full decode, then resized)
        assert photo.image.shape == load_photo(tmp_path / "big.png", max_pixels=100_000).image.shape


RSS_PROBE = """
import resource, sys
from jaxface.images import PHOTO_MAX_PIXELS, load_photo
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
photo = load_photo(sys.argv[1], max_pixels=PHOTO_MAX_PIXELS)
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(photo.image.shape[0], photo.image.shape[1], (after - before) // 1024)
"""


def test_10000x10000_jpeg_is_decoded_in_bounded_memory(tmp_path):
    big = tmp_path / "big.jpg"
    image = np.full((10000, 10000), 128, np.uint8)
    image[::64] = 40  # some structure, still a small file
    assert cv2.imwrite(str(big), image)
    del image
    out = subprocess.run(
        [sys.executable, "-c", RSS_PROBE, str(big)],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout.split()
    h, w, grown_mib = (int(v) for v in out)
    assert (h, w) == (2048, 2048)
    # a full decode is 100 MiB as grayscale and 300 MiB once replicated to BGR; the scaled decode is 1/16 of it
    assert grown_mib < 100, f"peak RSS grew by {grown_mib} MiB"


def test_unique_output_names():
    names = unique_output_names(
        ["a/x.jpg", "b/x.jpg", "x.png", "X.JPG", "c/x-2.jpg", "y.tif"], ".jpg"
    )
    assert names == ["x.jpg", "x-2.jpg", "x-3.jpg", "X-4.jpg", "x-2-2.jpg", "y.jpg"]
    assert len({n.casefold() for n in names}) == len(names)
    assert unique_output_names(["a/x.jpg", "b/x.jpg"], ".jpg", taken=["X.jpg"]) == [
        "x-2.jpg",
        "x-3.jpg",
    ]


def test_spreadsheet_safe():
    for risky in ("=HYPERLINK(1)", "+1", "-2+3", "@SUM(A1)", "\tx", "\rx", "  =1+1"):
        assert spreadsheet_safe(risky) == "'" + risky
    assert spreadsheet_safe("Obama") == "Obama" and spreadsheet_safe("") == ""


# ---- galleries: every kind of damage is a GalleryError naming the file -----------------------------------------
IDENTITY = {
    "recognizer": "mobilefacenet",
    "variant": "foamliu-112x112-128d",
    "embedding_size": 8,
    "weights_sha256": "90a00ba1" + "0" * 56,
}


def good_gallery(path, identity=IDENTITY):
    with Gallery.create(path, identity) as g:
        g.add_photo("Alice", np.eye(identity["embedding_size"])[0], "alice.jpg", "a" * 64)
        g.add_photo("Bob", np.eye(identity["embedding_size"])[1], "bob.jpg", "b" * 64)
    return path


def _sql(path, *statements):
    with sqlite3.connect(path) as db:
        for st in statements:
            db.execute(st[0], st[1:]) if isinstance(st, tuple) else db.execute(st)
    return path


def damage(kind, path):
    """A gallery at ``path`` with one kind of damage; returns the words its error must contain."""
    if kind == "not_sqlite":
        path.write_bytes(b"just some text, no database here\n" * 40)
        return ["not an SQLite database"]
    good_gallery(path)
    if kind == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
        return ["damaged"]
    if kind == "wrong_schema":
        _sql(path, "ALTER TABLE photos DROP COLUMN embedding")
        return ["table photos lacks column(s) embedding"]
    if kind == "future_version":
        _sql(path, "UPDATE meta SET value = '7' WHERE key = 'format_version'")
        return ["format version 7", "newer jaxface", "reads format version 1"]
    if kind == "bad_embedding_size_meta":
        _sql(path, "UPDATE meta SET value = 'eight' WHERE key = 'embedding_size'")
        return ["embedding_size must be a positive integer", "'eight'"]
    if kind == "nan_threshold":
        _sql(path, "INSERT INTO meta(key, value) VALUES ('threshold', 'nan')")
        return ["stored threshold", "[-1, 1]", "nan"]
    raise AssertionError(kind)


@pytest.mark.parametrize(
    "kind",
    [
        "not_sqlite",
        "truncated",
        "wrong_schema",
        "future_version",
        "bad_embedding_size_meta",
        "nan_threshold",
    ],
)
def test_damaged_gallery_is_refused_on_open(tmp_path, kind):
    path = tmp_path / "g.db"
    words = damage(kind, path)
    with pytest.raises(GalleryError) as info:
        Gallery.open(path, read_only=True)
    for word in [str(path), *words]:
        assert word in str(info.value), str(info.value)


@pytest.mark.parametrize(
    "blob, words",
    [
        (np.full(8, np.nan, "<f4").tobytes(), ["non-finite", "'Alice'", "--remove NAME"]),
        (np.ones(5, "<f4").tobytes(), ["20 bytes", "expected 8 float32 values (32 bytes)"]),
    ],
    ids=["nan_row", "wrong_size_row"],
)
def test_unusable_stored_rows_are_named(tmp_path, blob, words):
    path = good_gallery(tmp_path / "g.db")
    _sql(path, ("UPDATE photos SET embedding = ? WHERE source = 'alice.jpg'", blob))
    with Gallery.open(path) as g:  # still opens: --remove can repair it
        with pytest.raises(GalleryError) as info:
            g.match(np.eye(8)[:1])
        for word in ["alice.jpg", *words]:
            assert word in str(info.value), str(info.value)
        assert g.remove_person("Alice") == 1
        assert g.match(np.eye(8)[1:2]).names == ["Bob"]


def test_gallery_thresholds_and_queries_are_checked(tmp_path):
    path = tmp_path / "g.db"
    for bad in (5.0, -5.0, float("nan")):
        with pytest.raises(GalleryError, match=r"\[-1, 1\]"):
            Gallery.create(path, IDENTITY, threshold=bad)
        assert not path.exists()  # nothing half-made
    good_gallery(path)
    with Gallery.open(path) as g:
        for bad in (5.0, -5.0, float("nan")):
            with pytest.raises(GalleryError, match=r"\[-1, 1\]"):
                g.set_threshold(bad)
            with pytest.raises(GalleryError, match=r"\[-1, 1\]"):
                g.match(np.eye(8)[:1], bad)
        with pytest.raises(ValueError, match=r"query embedding\(s\) \[1\] of 2 hold non-finite"):
            g.match(np.stack([np.eye(8)[0], np.full(8, np.nan)]))
    folder = tmp_path / "folder.db"
    folder.mkdir()
    with pytest.raises(GalleryError, match="is a folder, expected a gallery file"):
        Gallery.open(folder)


# ---- commands, with the real weights ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    ident = require_shared("data", "identities")
    root = tmp_path_factory.mktemp("photos")
    return {
        "obama": letterbox(ident / "obama" / "fr_obama.jpg", root / "obama.jpg"),
        "obama_2": letterbox(ident / "obama" / "fr_obama2.jpg", root / "obama_2.jpg"),
        "biden": letterbox(ident / "biden" / "fr_biden.jpg", root / "biden.jpg"),
    }


def test_detect_draw_names_are_unique_and_inputs_untouched(weights_dir, photos, tmp_path, capsys):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    shutil.copy(photos["obama"], tmp_path / "a" / "x.jpg")
    shutil.copy(photos["biden"], tmp_path / "b" / "x.jpg")
    cv2.imwrite(str(tmp_path / "a" / "x.png"), cv2.imread(str(photos["obama_2"])))
    inputs = [tmp_path / "a" / "x.jpg", tmp_path / "b" / "x.jpg", tmp_path / "a" / "x.png"]
    before = [p.read_bytes() for p in inputs]
    out_json = tmp_path / "faces.json"
    # drawing into the folder of the inputs: the outputs get other names, nothing is overwritten
    code, out, err = run_cli(
        capsys,
        "detect",
        *inputs,
        "--weights",
        weights_dir,
        "--draw",
        tmp_path / "a",
        "--json",
        out_json,
    )
    assert code == 0, err
    assert [p.read_bytes() for p in inputs] == before
    drawn = [img["drawn"] for img in json.loads(out_json.read_text())["images"]]
    assert len(set(drawn)) == 3 and all(os.path.isfile(d) for d in drawn)
    assert not {os.path.realpath(d) for d in drawn} & {os.path.realpath(p) for p in inputs}
    # each drawing is of its own input (same size, different content)
    pictures = [cv2.imread(d) for d in drawn]
    assert all(p.shape == (SIZE, SIZE, 3) for p in pictures)
    assert not np.array_equal(pictures[0], pictures[1])


def test_detect_on_a_downscaled_photo_reports_original_pixels(
    weights_dir, photos, tmp_path, capsys
):
    small = tmp_path / "small.png"
    shutil.copy(photos["obama"], tmp_path / "small.jpg")
    cv2.imwrite(str(small), cv2.imread(str(tmp_path / "small.jpg")))
    big = tmp_path / "big.png"
    cv2.imwrite(str(big), cv2.resize(cv2.imread(str(small)), (4 * SIZE, 4 * SIZE)))
    out_json = tmp_path / "faces.json"
    code, out, err = run_cli(
        capsys,
        "detect",
        small,
        big,
        "--weights",
        weights_dir,
        "--json",
        out_json,
        "--max-pixels",
        SIZE * SIZE,
    )
    assert code == 0, err
    images = json.loads(out_json.read_text())["images"]
    assert "downscaled from 1280x1280 to 320x320" in images[1]["note"]
    a = np.asarray(images[0]["faces"][0]["box"])
    b = np.asarray(images[1]["faces"][0]["box"])
    np.testing.assert_allclose(b, 4 * a, atol=12)  # the file's own pixels (a 4x larger box)


def test_detect_names_each_bad_input_and_processes_the_rest(weights_dir, photos, tmp_path, capsys):
    (tmp_path / "empty_folder").mkdir()
    (tmp_path / "dir.jpg").mkdir()  # a folder is expanded to its images, even with a file's name
    bomb = png_bomb(tmp_path / "bomb.png")
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(photos["obama"].read_bytes()[:30])
    code, out, err = run_cli(
        capsys,
        "detect",
        photos["obama"],
        tmp_path / "empty_folder",
        tmp_path / "dir.jpg",
        bomb,
        cut,
        "--weights",
        weights_dir,
    )
    assert code == 1
    assert f"{photos['obama']}: 1 face(s)" in out
    for words in (
        "empty_folder: folder holds no images",
        "dir.jpg: folder holds no images",
        "bomb.png: PNG header declares 30000x30000",
        "cut.jpg: not a readable image",
    ):
        assert words in err, err
    # an unusable output is refused before any work
    code, _, err = run_cli(
        capsys,
        "detect",
        photos["obama"],
        "--weights",
        weights_dir,
        "--json",
        tmp_path / "missing" / "out.json",
    )
    assert code == 2 and "folder" in err and "missing" in err
    code, _, err = run_cli(
        capsys, "detect", photos["obama"], "--weights", weights_dir, "--json", photos["obama"]
    )
    assert code == 2 and "also an input" in err


@pytest.mark.parametrize("value", ["1.5", "-0.1", "nan"])
@pytest.mark.parametrize("command", ["detect", "identify", "enroll", "embed"])
def test_min_score_out_of_range_is_refused(weights_dir, photos, tmp_path, capsys, command, value):
    argv = {
        "detect": ["detect", photos["obama"]],
        "identify": ["identify", photos["obama"], "--gallery", tmp_path / "g.db"],
        "enroll": ["enroll", tmp_path, "--gallery", tmp_path / "g.db"],
        "embed": ["embed", photos["obama"], "--out", tmp_path / "e.npy"],
    }[command]
    code, _, err = run_cli(capsys, *argv, "--weights", weights_dir, "--min-score", value)
    assert code == 2 and "--min-score must be a number in [0, 1]" in err and value in err


@pytest.fixture(scope="module")
def enrolled(weights_dir, photos, tmp_path_factory):
    """A gallery with two people whose names are formulas to a spreadsheet."""
    root = tmp_path_factory.mktemp("enrolled")
    (root / "people" / "=Obama").mkdir(parents=True)
    (root / "people" / "@Biden").mkdir(parents=True)
    shutil.copy(photos["obama"], root / "people" / "=Obama" / "1.jpg")
    shutil.copy(photos["biden"], root / "people" / "@Biden" / "1.jpg")
    gallery = root / "g.db"
    assert (
        main(
            [
                "enroll",
                str(root / "people"),
                "--gallery",
                str(gallery),
                "--weights",
                str(weights_dir),
            ]
        )
        == 0
    )
    return gallery


@pytest.mark.parametrize("value", ["5", "-5", "nan"])
def test_threshold_out_of_range_is_refused(weights_dir, photos, enrolled, tmp_path, capsys, value):
    code, _, err = run_cli(
        capsys,
        "identify",
        photos["obama"],
        "--gallery",
        enrolled,
        "--weights",
        weights_dir,
        "--threshold",
        value,
    )
    assert (
        code == 2 and "--threshold must be a cosine similarity in [-1, 1]" in err and value in err
    )
    code, _, err = run_cli(
        capsys,
        "enroll",
        tmp_path,
        "--gallery",
        tmp_path / "new.db",
        "--weights",
        weights_dir,
        "--threshold",
        value,
    )
    assert code == 2 and "[-1, 1]" in err and not (tmp_path / "new.db").exists()


def test_identify_csv_escapes_formula_names_and_json_folder_is_checked(
    weights_dir, photos, enrolled, tmp_path, capsys
):
    out_csv = tmp_path / "ids.csv"
    code, out, err = run_cli(
        capsys,
        "identify",
        photos["obama_2"],
        photos["biden"],
        "--gallery",
        enrolled,
        "--weights",
        weights_dir,
        "--csv",
        out_csv,
    )
    assert code == 0, err
    import csv

    rows = list(csv.DictReader(out_csv.open()))
    assert {r["name"] for r in rows} == {"'=Obama", "'@Biden"}
    assert all(not r["name"].startswith(("=", "+", "-", "@")) for r in rows)
    code, _, err = run_cli(
        capsys,
        "identify",
        photos["obama"],
        "--gallery",
        enrolled,
        "--weights",
        weights_dir,
        "--json",
        tmp_path / "no_such_folder" / "ids.json",
    )
    assert code == 2 and "no_such_folder" in err and "does not exist" in err


@pytest.mark.parametrize(
    "kind", ["not_sqlite", "truncated", "wrong_schema", "future_version", "nan_row"]
)
def test_identify_with_a_damaged_gallery_exits_2(
    weights_dir, photos, enrolled, tmp_path, capsys, kind
):
    path = tmp_path / "g.db"
    if kind == "nan_row":
        shutil.copy(enrolled, path)
        _sql(path, ("UPDATE photos SET embedding = ?", np.full(128, np.nan, "<f4").tobytes()))
        words = ["non-finite", "=Obama"]
    else:
        words = damage(kind, path)
    code, _, err = run_cli(
        capsys, "identify", photos["obama"], "--gallery", path, "--weights", weights_dir
    )
    assert code == 2, err
    for word in [str(path), *words]:
        assert word in err, err
    if kind != "nan_row":  # (a NaN row can still be listed and removed: that is the repair)
        code, _, err = run_cli(capsys, "enroll", "--gallery", path, "--list")
        assert code == 2 and str(path) in err and words[0] in err, err


def test_gallery_and_report_paths_are_checked(weights_dir, enrolled, tmp_path, capsys, monkeypatch):
    people = tmp_path / "people"
    people.mkdir()
    code, _, err = run_cli(
        capsys,
        "enroll",
        people,
        "--gallery",
        tmp_path / "g.db",
        "--weights",
        weights_dir,
        "--report",
        tmp_path / "missing" / "report.json",
    )
    assert code == 2 and "missing" in err and "does not exist" in err
    code, _, err = run_cli(
        capsys, "enroll", people, "--gallery", tmp_path, "--weights", weights_dir
    )
    assert code == 2 and "is a folder, expected a gallery file" in err
    # root ignores file modes: the refusal of the OS is simulated where access is checked
    monkeypatch.setattr(os, "access", lambda path, mode: mode != os.R_OK)
    code, _, err = run_cli(capsys, "enroll", "--gallery", enrolled, "--list")
    assert code == 2 and "cannot read the file (permission denied)" in err
    monkeypatch.setattr(os, "access", lambda path, mode: mode != os.W_OK)
    code, out, err = run_cli(capsys, "enroll", "--gallery", enrolled, "--list")
    assert code == 0 and "=Obama: 1 photo(s)" in out  # a write-protected gallery can be listed
    code, _, err = run_cli(capsys, "enroll", "--gallery", enrolled, "--remove", "=Obama")
    assert code == 2 and "read-only" in err


def test_identify_names_each_bad_input_and_processes_the_rest(
    weights_dir, photos, enrolled, tmp_path, capsys
):
    (tmp_path / "empty").mkdir()
    bomb = png_bomb(tmp_path / "bomb.png")
    code, out, err = run_cli(
        capsys,
        "identify",
        photos["obama_2"],
        tmp_path / "empty",
        bomb,
        tmp_path / "gone.jpg",
        "--gallery",
        enrolled,
        "--weights",
        weights_dir,
    )
    assert code == 1
    assert "-> =Obama (similarity" in out
    for words in (
        "empty: folder holds no images",
        "bomb.png: PNG header declares",
        "gone.jpg: no such file",
    ):
        assert words in err, err


def test_enroll_refuses_non_finite_embeddings_and_names_unreadable_photos(
    weights_dir, photos, tmp_path, capsys, monkeypatch
):
    from jaxface.recognizer import Recognizer

    people = tmp_path / "people"
    (people / "obama").mkdir(parents=True)
    shutil.copy(photos["obama"], people / "obama" / "1.jpg")
    png_bomb(people / "obama" / "bomb.png")
    original = Recognizer.embed_aligned
    monkeypatch.setattr(
        Recognizer, "embed_aligned", lambda self, crops: np.full_like(original(self, crops), np.nan)
    )
    gallery = tmp_path / "g.db"
    code, _, err = run_cli(capsys, "enroll", people, "--gallery", gallery, "--weights", weights_dir)
    assert code == 1
    assert "1.jpg: not enrolled" in err and "not finite" in err and "nothing was enrolled" in err
    assert "bomb.png: unreadable" in err and "30000x30000" in err
    with Gallery.open(gallery, read_only=True) as g:
        assert g.people() == []


def test_embed_names_bad_inputs_and_writes_nothing(weights_dir, photos, tmp_path, capsys):
    out = tmp_path / "e.npy"
    bomb = png_bomb(tmp_path / "bomb.png")
    code, _, err = run_cli(
        capsys, "embed", photos["obama"], bomb, tmp_path, "--out", out, "--weights", weights_dir
    )
    assert code == 1
    assert "bomb.png: PNG header declares" in err and "is a directory" in err
    assert not out.exists() and not out.with_suffix(".json").exists()
    assert not list(tmp_path.glob("*.partial*"))
    code, _, err = run_cli(
        capsys,
        "embed",
        photos["obama"],
        "--out",
        tmp_path / "nowhere" / "e.npy",
        "--weights",
        weights_dir,
    )
    assert code == 2 and "does not exist" in err
