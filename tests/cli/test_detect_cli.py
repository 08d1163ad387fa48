"""`jaxface detect`: outputs, drawing, and bad inputs reported by name while the other images are processed."""

import json

import cv2
import numpy as np
from conftest import require_shared

from jaxface.cli import main


def test_detect_reports_bad_images_and_processes_the_rest(weights_dir, tmp_path, capsys):
    good = require_shared("data", "photos", "fr_obama_and_biden.jpg")
    image = cv2.imread(str(good))
    gray = tmp_path / "gray.png"
    cv2.imwrite(str(gray), cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
    rgba = tmp_path / "rgba.png"
    cv2.imwrite(str(rgba), cv2.cvtColor(image, cv2.COLOR_BGR2BGRA))
    empty = tmp_path / "empty.jpg"
    empty.write_bytes(b"")
    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"this is not a jpeg")
    out_json = tmp_path / "faces.json"
    draw = tmp_path / "drawn"
    rc = main(
        [
            "detect",
            str(good),
            str(gray),
            str(rgba),
            str(empty),
            str(junk),
            str(tmp_path / "missing.jpg"),
            "--weights",
            str(weights_dir),
            "--json",
            str(out_json),
            "--draw",
            str(draw),
            "--batch-size",
            "2",
        ]
    )
    assert rc == 1
    err = capsys.readouterr().err
    for name in ("empty.jpg", "junk.jpg", "missing.jpg"):
        assert name in err
    payload = json.loads(out_json.read_text())
    by_source = {img["source"]: img for img in payload["images"]}
    assert len(by_source[str(good)]["faces"]) == 3
    # grayscale and BGRA are converted (and say so), and find the same three faces
    assert len(by_source[str(gray)]["faces"]) == 3 and "grayscale" in by_source[str(gray)]["note"]
    assert len(by_source[str(rgba)]["faces"]) == 3 and "alpha" in by_source[str(rgba)]["note"]
    assert {e["source"] for e in payload["errors"]} == {
        str(empty),
        str(junk),
        str(tmp_path / "missing.jpg"),
    }
    face = by_source[str(good)]["faces"][0]
    assert len(face["box"]) == 4 and len(face["landmarks"]) == 5 and face["score"] > 0.9
    assert (draw / "fr_obama_and_biden.jpg").is_file()


def test_detect_no_face_photo_and_zero_size_array(weights_dir, capsys):
    rc = main(
        ["detect", str(require_shared("data", "photos", "no_face")), "--weights", str(weights_dir)]
    )
    assert rc == 0
    assert "0 face(s)" in capsys.readouterr().out
    from jaxface.detector import FaceDetector
    from jaxface.images import ImageError

    det = FaceDetector(weights_dir)
    try:
        det.detect([np.zeros((0, 10, 3), np.uint8)], ["zero.png"])
    except ImageError as exc:
        assert "zero.png" in str(exc) and "zero size" in str(exc)
    else:
        raise AssertionError("a zero-size image must be refused")


def test_wrong_weights_path_is_a_clear_error(tmp_path, capsys):
    rc = main(
        [
            "detect",
            str(require_shared("data", "photos", "no_face")),
            "--weights",
            str(tmp_path / "nowhere"),
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err
    assert "nowhere" in err and "weights_convert" in err
