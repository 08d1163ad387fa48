"""The same groups from a plain run, its relabel and a segmented run of the same footage (issue 24, item 3;
docs/batch.md, "Groups").

Real footage from ../shared (skipped with the reason when it is absent): one person filmed by two cameras (the
first and the last 30 frames of YouTube Faces Aishwarya_Rai/0) and another person's camera (the first 40 frames of
Aaron_Guiel/5, with a background face), no gallery, so every track with a usable face is grouped. The plain and
the segmented run are made once per module and shared by the tests.
"""

import csv
import json
import shutil
from pathlib import Path

import pytest
from conftest import csv_track_rows

from jaxface import batch
from tracking.stitch import compare_tracks

SEGMENT_FRAMES, OVERLAP = 16, 5


def _frames(folder: Path, src: Path, which) -> Path:
    folder.mkdir()
    frames = sorted(p for p in src.iterdir() if p.suffix.lower() in (".jpg", ".png"))
    for p in [frames[i] for i in which(len(frames))]:
        (folder / p.name).symlink_to(p.resolve())
    return folder


@pytest.fixture(scope="module")
def group_runs(weights_dir, tmp_path_factory):
    from conftest import require_shared

    from jaxface.pipeline import FacePipeline
    from jaxface.run import run_to_directory
    from jaxface.scale.local import run_segmented

    rai = require_shared("data", "youtube_faces", "Aishwarya_Rai", "0")
    aaron = require_shared("data", "youtube_faces", "Aaron_Guiel", "5")
    root = tmp_path_factory.mktemp("group_runs")
    inputs = [
        str(_frames(root / "rai_first", rai, lambda n: range(0, 30))),
        str(_frames(root / "rai_last", rai, lambda n: range(n - 30, n))),
        str(_frames(root / "aaron_first", aaron, lambda n: range(0, 40))),
    ]
    pipe = FacePipeline(None, weights_dir)
    plain = run_to_directory(pipe, inputs, root / "plain", progress=False)
    seg = run_segmented(
        pipe,
        inputs,
        root / "seg",
        segment_frames=SEGMENT_FRAMES,
        overlap=OVERLAP,
        progress=False,
    )
    return {
        "root": root,
        "inputs": inputs,
        "plain": (root / "plain", plain),
        "seg": (root / "seg", seg),
    }


_rows = csv_track_rows


def _labels(out: Path) -> dict:
    """(camera, track id) -> the label of its rows (one per track)."""
    summary = json.loads((out / "summary.json").read_text())
    labels = {}
    for cam, info in summary["cameras"].items():
        for fields in csv.reader(open(out / info["csv"], encoding="utf-8")):
            assert labels.setdefault((cam, int(fields[1])), fields[10]) == fields[10]
    return labels


@pytest.mark.slow
def test_the_plain_run_groups_one_person_across_two_cameras_and_not_the_other(group_runs):
    out, rep = group_runs["plain"]
    assert rep["status"] == "complete" and rep["batch"]["names"] == "final"
    labels = _labels(out)
    summary = json.loads((out / "summary.json").read_text())
    cams = {Path(info["path"]).name: cam for cam, info in summary["cameras"].items()}
    longest = {}
    for (cam, tid), _ in labels.items():
        n = sum(
            1 for _ in open(out / summary["cameras"][cam]["csv"]) if _.split(",")[1] == str(tid)
        )
        if n > longest.get(cam, (0, None))[0]:
            longest[cam] = (n, tid)
    main = {name: labels[(cams[name], longest[cams[name]][1])] for name in cams}
    # her two cameras' main tracks are one group, his is another
    assert main["rai_first"].startswith(batch.GROUP_PREFIX)
    assert main["rai_first"] == main["rai_last"] != main["aaron_first"]
    assert summary["groups"][main["rai_first"]]["grouping"]["tracks"] >= 2


@pytest.mark.slow
def test_relabel_without_gallery_gives_the_plain_runs_groups(group_runs, tmp_path):
    out, _ = group_runs["plain"]
    copy = tmp_path / "relabelled"
    shutil.copytree(out, copy, symlinks=True)
    info = batch.relabel(copy, None, no_gallery=True)
    assert info["groups"] == len(json.loads((out / "summary.json").read_text())["groups"])
    assert _labels(copy) == _labels(out)
    summary = json.loads((out / "summary.json").read_text())
    again = json.loads((copy / "summary.json").read_text())
    assert again["groups"] == summary["groups"]  # the same groups, tracks, spans and explanations
    for info in summary["cameras"].values():
        assert (copy / info["csv"]).read_text() == (out / info["csv"]).read_text()


@pytest.mark.slow
def test_a_segmented_run_gives_the_plain_runs_groups(group_runs):
    out_p, _ = group_runs["plain"]
    out_s, rep_s = group_runs["seg"]
    assert rep_s["status"] == "complete"
    summary_p = json.loads((out_p / "summary.json").read_text())
    summary_s = json.loads((out_s / "summary.json").read_text())
    assert len(summary_s["run"]["segments"]) > len(summary_p["cameras"])  # really cut in segments
    assert list(summary_s["cameras"]) == list(summary_p["cameras"])
    # the matched rows (one to one by IoU per frame) carry the same labels in both runs: the same groups, numbered
    # alike; no track of the segmented run covers two of the plain run's
    seen_p, seen_s = set(), set()
    for cam in summary_p["cameras"]:
        (a, names_a), (b, names_b) = _rows(out_p, cam), _rows(out_s, cam)
        cmp = compare_tracks(a, b, reference_labels=names_a, other_labels=names_b)
        assert cmp["matched"] >= 0.95 * len(a.frames), cmp
        assert cmp["label_differences"] == 0, (cam, cmp)
        assert cmp["id_joins"] == {}, cmp
        seen_p |= set(names_a)
        seen_s |= set(names_b)
    assert seen_s == seen_p and any(n.startswith(batch.GROUP_PREFIX) for n in seen_p)
    assert summary_s["groups"].keys() == summary_p["groups"].keys()
