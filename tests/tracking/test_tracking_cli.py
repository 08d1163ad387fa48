"""MOTChallenge reading/writing, bad-input treatment and the ``python -m tracking`` command.

Every command run below tracks two good streams of at most 64 frames with 8 detection slots, so the
whole file compiles the tracker once.
"""

import json
import os

import numpy as np
import pytest

from tracking import motio
from tracking.__main__ import main, output_names

NUM_FRAMES = 20


def det_rows(num_frames=NUM_FRAMES, objects=((100.0, 2.0), (300.0, -1.5)), frame_offset=0):
    """MOTChallenge detection rows of objects moving horizontally (x0, px per frame)."""
    rows = []
    for frame in range(1, num_frames + 1):
        for x0, speed in objects:
            left = x0 + speed * frame
            rows.append(f"{frame + frame_offset},-1,{left:.3f},80.5,40.25,100.75,0.9,-1,-1,-1")
    return rows


def write(path, lines):
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def test_read_good_file(tmp_path):
    sequence = motio.read_detections(write(tmp_path / "det.txt", det_rows()))
    assert sequence.num_frames == NUM_FRAMES and len(sequence.frames) == 2 * NUM_FRAMES
    assert sequence.max_detections_per_frame == 2
    np.testing.assert_allclose(sequence.boxes_xyxy[0], [102.0, 80.5, 142.25, 181.25])
    assert sequence.issues.num_skipped == 0 and sequence.issues.describe() == "no problems"


def test_bad_rows_are_skipped_and_counted_with_line_numbers(tmp_path):
    lines = det_rows(3)
    lines[1] = "2,-1,abc,1,2,3,0.5"  # line 2: non-numeric
    lines[2] = "2,-1,10,20"  # line 3: too few fields
    lines += [
        "0,-1,1,1,5,5,0.9",  # line 7: frame 0
        "2.5,-1,1,1,5,5,0.9",  # line 8: fractional frame
        "3,-1,nan,1,5,5,0.9",  # line 9: NaN
        "3,-1,1,1,inf,5,0.9",  # line 10: infinite width
        "3,-1,1,1,-4,5,0.9",  # line 11: negative width
        "3,-1,1,1,4,0,0.9",  # line 12: zero height
    ]
    sequence = motio.read_detections(write(tmp_path / "det.txt", lines))
    skipped = sequence.issues.skipped
    assert skipped == {"unparsable": 2, "bad_frame": 2, "non_finite": 2, "non_positive_size": 2}
    assert sequence.issues.examples["unparsable"] == [2, 3]
    assert sequence.issues.examples["non_positive_size"] == [11, 12]
    assert len(sequence.frames) == 4
    assert "lines 7, 8" in sequence.issues.describe()


def test_out_of_order_rows_are_sorted_and_gaps_become_empty_frames(tmp_path):
    lines = ["5,-1,1,1,5,5,0.9", "2,-1,1,1,5,5,0.8", "2,-1,9,9,5,5,0.7", "1,-1,3,3,5,5,0.6"]
    sequence = motio.read_detections(write(tmp_path / "det.txt", lines))
    assert sequence.frames.tolist() == [1, 2, 2, 5]
    assert sequence.scores.tolist() == [0.6, 0.8, 0.7, 0.9]  # order within a frame is kept
    assert sequence.issues.out_of_order == 2 and sequence.issues.empty_frames == 2
    assert sequence.num_frames == 5


@pytest.mark.parametrize(
    "content, message",
    [
        (b"", "empty detection file"),
        (b"\n\n", "empty detection file"),
        (b"x,y\nfoo\n", "no usable detection row"),
        (b"\x89PNG\r\n\x1a\n\xff\xfe", "binary data"),
    ],
)
def test_unusable_files_raise_naming_the_file(tmp_path, content, message):
    path = tmp_path / "broken.txt"
    path.write_bytes(content)
    with pytest.raises(motio.MotFormatError, match=message) as error:
        motio.read_detections(path)
    assert str(path) in str(error.value)


def test_missing_file_and_strict_mode(tmp_path):
    with pytest.raises(motio.MotFormatError, match="cannot read"):
        motio.read_detections(tmp_path / "nope.txt")
    lines = det_rows(2) + ["3,-1,1,1,-4,5,0.9"]
    with pytest.raises(
        motio.MotFormatError, match=r"det\.txt:5: bad detection row \(non_positive_size\)"
    ):
        motio.read_detections(write(tmp_path / "det.txt", lines), strict=True)


def test_pad_sequences_and_too_many_detections(tmp_path):
    sequence = motio.read_detections(write(tmp_path / "a.txt", det_rows(4)))
    boxes, scores, valid = motio.pad_sequences([sequence], max_detections=3, num_frames=6)
    assert boxes.shape == (6, 1, 3, 4) and valid[:4, 0].sum(axis=1).tolist() == [2, 2, 2, 2]
    assert not valid[4:].any()
    with pytest.raises(
        ValueError, match=r"a\.txt: frame 1 has 2 detections; expected at most max_detections=1"
    ):
        motio.pad_sequences([sequence], max_detections=1)


def test_track_rows_round_trip(tmp_path):
    path = tmp_path / "out.txt"
    motio.write_tracks(
        path, np.array([1, 2]), np.array([7, 7]), np.array([[1.0, 2.0, 11.5, 22.25]] * 2)
    )
    assert path.read_text().splitlines()[0] == "1,7,1.00,2.00,10.50,20.25,1,-1,-1,-1"
    rows = motio.read_mot_rows(path)
    assert rows.shape == (2, 10) and rows[1, 1] == 7


def test_output_names():
    assert output_names(["a/TUD-Campus/det.txt", "b/MOT-02/det/det.txt", "c/cam3.txt"]) == [
        "TUD-Campus.txt",
        "MOT-02.txt",
        "cam3.txt",
    ]
    with pytest.raises(ValueError, match="same output file"):
        output_names(["x/seq/det.txt", "y/seq/det.txt"])


@pytest.fixture
def inputs(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    good_a = write(folder / "cam_a.txt", det_rows())
    good_b = write(folder / "cam_b.txt", det_rows(objects=((50.0, 3.0),)))
    bad_rows = det_rows(objects=((200.0, 1.0),))
    bad_rows[4] = "5,-1,1,1,-4,5,0.9"
    bad_rows.insert(7, "nonsense")
    with_bad_rows = write(folder / "cam_rows.txt", bad_rows)
    empty = write(folder / "cam_empty.txt", [])
    missing = str(folder / "cam_missing.txt")
    return {"a": good_a, "b": good_b, "rows": with_bad_rows, "empty": empty, "missing": missing}


def test_command_tracks_good_files_and_reports_failed_ones(tmp_path, inputs, capsys):
    out = tmp_path / "out"
    summary = tmp_path / "summary.json"
    argv = [inputs["a"], inputs["empty"], inputs["missing"], inputs["b"], "--out", str(out)]
    assert main(argv + ["--summary-json", str(summary)]) == 1
    err = capsys.readouterr().err
    assert f"{inputs['empty']}: empty detection file" in err
    assert f"{inputs['missing']}: cannot read" in err
    assert sorted(os.listdir(out)) == ["cam_a.txt", "cam_b.txt"]
    report = json.loads(summary.read_text())
    assert sorted(report["failed"]) == sorted([inputs["empty"], inputs["missing"]])
    assert report["files"][inputs["a"]]["rows_written"] > 0
    # The good streams are unaffected by the failed files: same output as a clean run.
    clean = tmp_path / "clean"
    assert main([inputs["a"], inputs["b"], "--out", str(clean)]) == 0
    for name in ("cam_a.txt", "cam_b.txt"):
        assert (out / name).read_text() == (clean / name).read_text()
    rows = motio.read_mot_rows(out / "cam_a.txt")
    assert set(rows[:, 1].tolist()) == {1.0, 2.0}  # two objects, two ids


def test_command_skips_bad_rows_and_strict_mode_fails_the_file(tmp_path, inputs, capsys):
    summary = tmp_path / "summary.json"
    argv = [
        inputs["a"],
        inputs["rows"],
        "--out",
        str(tmp_path / "out"),
        "--summary-json",
        str(summary),
    ]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert f"warning: {inputs['rows']}: skipped 2 rows" in err
    entry = json.loads(summary.read_text())["files"][inputs["rows"]]
    assert (
        entry["skipped_rows"]["non_positive_size"] == 1 and entry["skipped_rows"]["unparsable"] == 1
    )
    strict = [
        inputs["a"],
        inputs["b"],
        inputs["rows"],
        "--out",
        str(tmp_path / "strict"),
        "--strict",
    ]
    assert main(strict) == 1
    assert f"{inputs['rows']}:5: bad detection row (non_positive_size)" in capsys.readouterr().err
    assert sorted(os.listdir(tmp_path / "strict")) == ["cam_a.txt", "cam_b.txt"]


def test_command_usage_errors(tmp_path, inputs, capsys):
    assert main([inputs["a"], "--out", str(tmp_path), "--max-age", "-2"]) == 2
    assert "max_age must be an int >= 0, received -2" in capsys.readouterr().err
    with pytest.raises(SystemExit) as error:
        main([inputs["a"]])  # --out missing
    assert error.value.code == 2
