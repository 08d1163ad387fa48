"""OUTDIR/report.html: content, escaping, bounds, bad inputs, atomic writing, headless Chromium.

Every run folder here is made by hand in tmp_path: a summary.json as jaxface.job.sinks writes it
(plus ``groups``), a tracks.db in the shared contract's schema, and small JPEG thumbnails made at
run time (solid colours).
"""

import base64
import json
import os
import re
import shutil
import sqlite3
import subprocess
from html.parser import HTMLParser

import cv2
import numpy as np
import pytest

from jaxface.batch import report as rp
from jaxface.batch import report_data
from jaxface.batch.report import ReportError, build_report, write_report

GREEN_BGR = (0, 200, 0)
ORANGE_BGR = (0, 128, 255)


def jpeg(colour_bgr, size: int = 112, quality: int = 95) -> bytes:
    img = np.zeros((size, size, 3), np.uint8)
    img[:] = colour_bgr
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def span(ranges, track_ids, fps=25.0):
    frames = int(sum(b - a for a, b in ranges) * fps)
    return {
        "frames": frames,
        "first_frame": int(ranges[0][0] * fps) + 1,
        "last_frame": int(ranges[-1][1] * fps),
        "first_time_s": ranges[0][0],
        "last_time_s": ranges[-1][1],
        "time_ranges_s": [list(r) for r in ranges],
        "track_ids": list(track_ids),
    }


def entry(cams: dict) -> dict:
    return {"cameras": cams, "total_frames": sum(c["frames"] for c in cams.values())}


def camera(path, frames=3000, fps=25.0):
    return {
        "path": path,
        "kind": "video",
        "fps": fps,
        "frames_expected": frames,
        "size": [640, 360],
        "csv": "x.csv",
    }


def base_summary():
    """Two cameras of 120 s; alice on both, bob on cam1, one group, plain unknown."""
    return {
        "status": "complete",
        "cameras": {"cam0": camera("/data/cam0.mp4"), "cam1": camera("/data/cam1/")},
        "identities": {
            "alice": entry(
                {
                    "cam0": span([(0.0, 30.0), (60.0, 90.0)], [1, 2]),
                    "cam1": span([(10.0, 20.0)], [7]),
                }
            ),
            "bob": entry({"cam1": span([(40.0, 50.0)], [8])}),
            "unknown": entry({"cam0": span([(5.0, 6.0)], [3])}),
        },
        "groups": {"unknown-1": entry({"cam0": span([(100.0, 110.0)], [4])})},
        "errors": [{"camera": "cam1", "error": "frame 17 could not be decoded", "fatal": False}],
        "run": {"jaxface_version": "0.1.0", "backend": "cpu"},
    }


def write_store(path, tracks, thumbs, meta=None):
    """tracks: [(camera, track_id, identity)];
    thumbs: [(camera, track_id, rank, frame, quality, jpeg bytes)]."""
    con = sqlite3.connect(path)
    con.execute(
        "CREATE TABLE tracks(camera TEXT, track_id INTEGER, first_frame INTEGER,"
        " last_frame INTEGER,"
        " num_rows INTEGER, online_identity TEXT, identity TEXT, similarity REAL,"
        " PRIMARY KEY (camera, track_id))"
    )
    con.execute(
        "CREATE TABLE thumbnails(camera TEXT, track_id INTEGER, rank INTEGER, frame INTEGER,"
        " quality REAL, jpeg BLOB)"
    )
    con.execute("CREATE TABLE meta(key TEXT PRIMARY KEY, value TEXT)")
    for cam, tid, ident in tracks:
        con.execute(
            "INSERT INTO tracks VALUES (?, ?, 1, 10, 10, ?, ?, 0.6)", (cam, tid, ident, ident)
        )
    con.executemany("INSERT INTO thumbnails VALUES (?, ?, ?, ?, ?, ?)", thumbs)
    for k, v in (meta or {"schema_version": "1", "recognizer": "mobilefacenet"}).items():
        con.execute("INSERT INTO meta VALUES (?, ?)", (k, v))
    con.commit()
    con.close()


def make_run(tmp_path, summary=None, store=True):
    out = tmp_path / "run"
    out.mkdir()
    summary = summary or base_summary()
    (out / "summary.json").write_text(json.dumps(summary))
    if store:
        tracks = [
            ("cam0", 1, "alice"),
            ("cam0", 2, "alice"),
            ("cam1", 7, "alice"),
            ("cam1", 8, "bob"),
            ("cam0", 3, "unknown"),
            ("cam0", 4, "unknown-1"),
        ]
        thumbs = [
            ("cam0", 1, 0, 12, 0.9, jpeg(GREEN_BGR)),
            ("cam0", 1, 1, 15, 0.5, jpeg(GREEN_BGR)),
            ("cam1", 7, 0, 30, 0.8, jpeg(GREEN_BGR)),
            ("cam1", 8, 0, 40, 0.7, jpeg(ORANGE_BGR)),
            ("cam0", 4, 0, 99, 0.6, jpeg((200, 0, 0))),
        ]
        write_store(out / "tracks.db", tracks, thumbs)
    return out


class Dom(HTMLParser):
    """Elements (tag, attrs) and the text of a page, as an HTML parser sees them."""

    def __init__(self, text):
        super().__init__(convert_charrefs=True)
        self.elements = []
        self.text = []
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        self.elements.append((tag, dict(attrs)))

    def handle_data(self, data):
        self.text.append(data)

    def tags(self, tag):
        return [a for t, a in self.elements if t == tag]

    def all_text(self):
        return "".join(self.text)


def card_titles(page: str) -> list[str]:
    return [
        Dom(m).all_text()
        for m in re.findall(r'<section class="card[^"]*" id="c\d+"><h3>(.*?)</h3>', page)
    ]


# ------------------------------------------------------------------------------------------------
# content


def test_page_has_every_label_camera_counts_and_thumbnails(tmp_path):
    out = make_run(tmp_path)
    problems = []
    path = write_report(out, problems=problems)
    assert path == out / "report.html"
    page = path.read_text(encoding="utf-8")
    assert problems == []
    # people by total time (alice 70 s, bob 10 s), then groups, then unknown
    assert card_titles(page) == ["alice", "bob", "unknown-1", "unknown"]
    dom = Dom(page)
    imgs = dom.tags("img")
    # alice: two crops of track 1 and one of track 7; bob one; the group one; unknown none
    assert len(imgs) == 5
    assert all(a["src"].startswith("data:image/jpeg;base64,") for a in imgs)
    # per camera: cam0 has tracks 1-4 in the store, person alice; cam1 tracks 7-8, alice and bob
    cameras = page[page.index('<h2 id="cameras">') : page.index('<h2 id="errors">')]
    rows = re.findall(r"<tr><td>(cam\d)</td>(.*?)</tr>", cameras)
    cells = {
        cam: [Dom(c).all_text() for c in re.findall(r"<td[^>]*>(.*?)</td>", rest)]
        for cam, rest in rows
    }
    # input, kind, size, fps, frames, duration, tracks, people, groups, errors
    assert cells["cam0"][2:] == ["640x360", "25.00", "3000", "2 min 00 s", "4", "1", "1", "0"]
    assert cells["cam1"][2:] == ["640x360", "25.00", "3000", "2 min 00 s", "2", "2", "0", "1"]
    text = dom.all_text()
    assert "frame 17 could not be decoded" in text
    assert "1 min 10 s" in text  # alice's total time: 30 + 30 + 10 s


def test_thumbnails_best_crop_of_each_track_first_and_capped(tmp_path):
    summary = base_summary()
    ids = list(range(1, 21))
    summary["identities"] = {"carol": entry({"cam0": span([(0.0, 100.0)], ids)})}
    summary["groups"] = {}
    out = make_run(tmp_path, summary, store=False)
    thumbs = []
    for tid in ids:
        for rank in range(3):
            # quality rises with the track id; rank 0 is each track's best
            thumbs.append(
                ("cam0", tid, rank, 100 * tid + rank, tid / 100 - rank / 1000, jpeg(GREEN_BGR))
            )
    write_store(out / "tracks.db", [("cam0", t, "carol") for t in ids], thumbs)
    page = write_report(out).read_text()
    imgs = Dom(page).tags("img")
    assert len(imgs) == rp.MAX_THUMBS_PER_LABEL
    # the rank-0 crops of the six best tracks, best first
    assert [re.search(r"track (\d+), frame (\d+)", a["alt"]).groups() for a in imgs] == [
        (str(t), str(100 * t)) for t in range(20, 14, -1)
    ]
    assert "6 of 60 face crops shown" in page


def test_page_budget_bounds_the_images(tmp_path, monkeypatch):
    summary = base_summary()
    labels = {f"p{i:02d}": entry({"cam0": span([(i, i + 1.0)], [i + 1])}) for i in range(10)}
    summary["identities"] = labels
    summary["groups"] = {}
    out = make_run(tmp_path, summary, store=False)
    one = jpeg(GREEN_BGR)
    write_store(
        out / "tracks.db",
        [("cam0", i + 1, f"p{i:02d}") for i in range(10)],
        [("cam0", i + 1, 0, 1, 0.5, one) for i in range(10)],
    )
    monkeypatch.setattr(report_data, "THUMB_BUDGET_BYTES", 3 * len(one) + 10)
    rep = build_report(out)
    assert len(Dom(rep.html).tags("img")) == 3
    assert any("fewer thumbnails than available" in n for n in rep.notes)
    assert rep.html.count("the page budget for images is used up") == 7


def test_a_small_budget_gives_every_card_one_face_before_a_second(tmp_path, monkeypatch):
    summary = base_summary()
    summary["identities"] = {
        "many": entry({"cam0": span([(0.0, 50.0)], [1, 2, 3, 4, 5])}),
        "one": entry({"cam0": span([(60.0, 61.0)], [6])}),
    }
    summary["groups"] = {"unknown-1": entry({"cam0": span([(70.0, 71.0)], [7])})}
    out = make_run(tmp_path, summary, store=False)
    crop = jpeg(GREEN_BGR)
    write_store(
        out / "tracks.db",
        [("cam0", t, "many") for t in range(1, 6)] + [("cam0", 6, "one"), ("cam0", 7, "unknown-1")],
        [("cam0", t, 0, t, 1.0 - t / 10, crop) for t in range(1, 8)],
    )
    monkeypatch.setattr(report_data, "THUMB_BUDGET_BYTES", 4 * len(crop))
    page = build_report(out).html
    per_card = [len(Dom(c).tags("img")) for c in re.split(r'<section class="card', page)[1:]]
    assert per_card == [2, 1, 1]


def test_timeline_bar_positions_and_axis(tmp_path):
    summary = base_summary()
    # alice's cam0 ranges on a 120 s axis: 0-30 s and 60-90 s
    page = write_report(make_run(tmp_path, summary)).read_text()
    alice = page[page.index("<h3>alice</h3>") : page.index("<h3>bob</h3>")]
    lanes = re.findall(
        r'<div class="lane"><span class="cam" title="([^"]*)">.*?</div></div>', alice
    )
    assert lanes == ["cam0", "cam1"]  # one lane per camera of the run
    bars = re.findall(r'<i style="left:([0-9.]+)%;width:([0-9.]+)%" title="([^"]*)"></i>', alice)
    assert [(float(a), float(b), t) for a, b, t in bars] == [
        (0.0, 25.0, "0.0 s-30.0 s"),
        (50.0, 25.0, "60.0 s-90.0 s"),
        (pytest.approx(8.333, abs=0.01), pytest.approx(8.333, abs=0.01), "10.0 s-20.0 s"),
    ]
    tick = r'<span(?: class="\w+")? style="left:[0-9.]+%">([0-9:. s]+)</span>'
    ticks = re.findall(tick, alice)
    assert ticks[0] == "0:00" and ticks[-1] == "2:00" and "1:00" in ticks
    # under a minute the axis reads seconds
    summary["cameras"] = {"cam0": camera("/x.mp4", frames=230)}  # 9.2 s
    summary["identities"] = {"alice": entry({"cam0": span([(1.0, 2.0)], [1])})}
    summary["groups"] = {}
    (tmp_path / "short").mkdir()
    short = write_report(make_run(tmp_path / "short", summary, store=False)).read_text()
    assert re.findall(tick, short) == [
        "0 s",
        "1 s",
        "2 s",
        "3 s",
        "4 s",
        "5 s",
        "6 s",
        "7 s",
        "8 s",
        "9.2 s",
    ]


def test_hours_of_footage_and_many_ranges_stay_bounded(tmp_path):
    hours = 3 * 3600.0
    summary = base_summary()
    summary["cameras"] = {
        f"cam{c}": camera(f"/x/{c}.mp4", frames=int(hours * 25)) for c in range(4)
    }
    rng = np.random.default_rng(0)
    idents = {}
    for p in range(150):
        cams = {}
        for c in range(4):
            starts = np.sort(rng.uniform(0, hours - 5, 400))
            ranges = [(round(float(s), 3), round(float(s) + 2.0, 3)) for s in starts]
            cams[f"cam{c}"] = span(ranges, range(1000 * p + 10 * c, 1000 * p + 10 * c + 5))
        idents[f"person {p}"] = entry(cams)
    summary["identities"] = idents
    summary["groups"] = {}
    out = make_run(tmp_path, summary, store=False)
    page = write_report(out).read_text()
    assert len(card_titles(page)) == 150
    for lane in re.findall(r'<div class="track"[^>]*>(.*?)</div>', page):
        assert lane.count("<i ") <= rp.TIMELINE_BINS + 1
    assert "3:00:00" in page  # the axis reads h:mm:ss
    # bounded by the lanes (150 people x 4 cameras x at most TIMELINE_BINS + 1 short bars), not by
    # the 240,000 ranges in the summary
    assert len(page.encode()) < 150 * 4 * (rp.TIMELINE_BINS + 1) * 70


# ------------------------------------------------------------------------------------------------
# escaping and offline


HOSTILE = '<script>alert("x")</script>'
HOSTILE_CAM = "<img src=x onerror=alert(1)>&\"'"


def hostile_summary():
    summary = base_summary()
    summary["cameras"][HOSTILE_CAM] = camera('/tmp/"><script>alert(2)</script>.mp4')
    summary["identities"][HOSTILE] = entry({HOSTILE_CAM: span([(1.0, 2.0)], [5])})
    summary["identities"]["bad\ud800text\x00\x07"] = entry({"cam0": span([(1.0, 2.0)], [6])})
    summary["errors"].append({"camera": HOSTILE_CAM, "error": "</td></table><script>x</script>"})
    summary["run"]["note"] = "<b>bold</b>"
    return summary


def test_strings_from_the_data_cannot_inject_html(tmp_path):
    out = make_run(tmp_path, hostile_summary())
    page = write_report(out).read_text(encoding="utf-8")
    dom = Dom(page)
    assert dom.tags("script") == []
    assert all(a["src"].startswith("data:image/jpeg;base64,") for a in dom.tags("img"))
    assert not any(k.startswith("on") for _, attrs in dom.elements for k in attrs)
    assert dom.tags("b") and all(not a for a in dom.tags("b"))  # only the page's own <b>
    text = dom.all_text()
    assert HOSTILE in text and HOSTILE_CAM in text and "<b>bold</b>" in text
    assert HOSTILE in card_titles(page)
    assert "bad\ufffdtext\ufffd\ufffd" in card_titles(page)  # lone surrogate and controls replaced


def test_page_is_offline_and_script_free(tmp_path):
    page = write_report(make_run(tmp_path)).read_text()
    assert "<script" not in page.lower()
    assert not re.search(r"(?i)\b(?:https?:|//[a-z]|url\()", page)
    csp = [a for a in Dom(page).tags("meta") if a.get("http-equiv") == "Content-Security-Policy"]
    assert csp and "default-src 'none'" in csp[0]["content"]
    assert "img-src data:" in csp[0]["content"]


# ------------------------------------------------------------------------------------------------
# missing and bad inputs


def test_missing_store_gives_a_page_without_thumbnails(tmp_path):
    out = make_run(tmp_path, store=False)
    problems = []
    page = write_report(out, problems=problems).read_text()
    assert problems == []
    assert Dom(page).tags("img") == []
    assert "tracks.db is not in the run folder" in page
    assert card_titles(page) == ["alice", "bob", "unknown-1", "unknown"]
    # tracks counted from the summary's track ids
    assert re.search(r"<tr><td>cam0</td>(?:<td[^>]*>[^<]*</td>){6}<td class=n>4</td>", page)


def test_corrupt_store_is_named_and_the_page_still_made(tmp_path, capsys):
    out = make_run(tmp_path, store=False)
    (out / "tracks.db").write_bytes(b"this is not a database" * 100)
    problems = []
    page = write_report(out, problems=problems).read_text()
    assert len(problems) == 1
    assert problems[0].startswith(f"{out / 'tracks.db'}: cannot be read as a SQLite database")
    assert f"warning: report: {out / 'tracks.db'}: cannot be read" in capsys.readouterr().err
    assert card_titles(page) == ["alice", "bob", "unknown-1", "unknown"]


def test_store_without_thumbnails_table(tmp_path):
    out = make_run(tmp_path, store=False)
    con = sqlite3.connect(out / "tracks.db")
    con.execute("CREATE TABLE meta(key TEXT PRIMARY KEY, value TEXT)")
    con.commit()
    con.close()
    rep = build_report(out)
    assert any("no tracks table" in p for p in rep.problems)
    assert any("no thumbnails table" in p for p in rep.problems)
    assert Dom(rep.html).tags("img") == []


def test_thumbnails_that_are_not_jpeg_are_left_out_and_named(tmp_path):
    out = make_run(tmp_path, store=False)
    good = jpeg(GREEN_BGR)
    write_store(
        out / "tracks.db",
        [("cam0", 1, "alice"), ("cam0", 2, "alice")],
        [
            ("cam0", 1, 0, 1, 0.9, b"<script>alert(1)</script>"),
            ("cam0", 1, 1, 2, 0.8, b"\xff\xd8\xff" + b"\0" * 50),  # JPEG magic, no image
            ("cam0", 2, 0, 3, 0.7, good),
            ("cam0", 2, 1, 4, 0.6, b"x" * (rp.MAX_THUMB_BYTES + 1)),
        ],
    )
    rep = build_report(out)
    imgs = Dom(rep.html).tags("img")
    assert len(imgs) == 1 and "track 2, frame 3" in imgs[0]["alt"]
    assert any("2 thumbnail(s) are not decodable JPEG data" in p for p in rep.problems)
    assert any("larger than" in p and "cam0 track 2 rank 1" in p for p in rep.problems)


def test_malformed_entries_are_reported_and_the_rest_shown(tmp_path):
    summary = base_summary()
    summary["identities"]["dave"] = {
        "cameras": {
            "cam0": {
                "frames": "many",
                "time_ranges_s": [[1.0, 2.0], [float("nan"), 3.0], [5.0, 4.0], "x", [-1, 2]],
                "track_ids": [1, "two"],
            },
            "cam1": [1, 2],
        },
        "total_frames": 5,
    }
    summary["identities"]["eve"] = "not an object"
    summary["identities"]["frank"] = entry({"cam9": span([(1.0, 2.0)], [1])})
    out = make_run(tmp_path, summary, store=False)
    problems = []
    page = write_report(out, problems=problems).read_text()
    joined = "\n".join(problems)
    assert "identities['dave'].cameras['cam0'].frames: expected a count, got 'many'" in joined
    assert (
        "identities['dave'].cameras['cam0'].time_ranges_s" in joined and "4 other value" in joined
    )
    assert "identities['dave'].cameras['cam0'].track_ids" in joined
    assert "identities['dave'].cameras['cam1']: expected an object" in joined
    assert "identities['eve']: expected an object, got 'not an object'" in joined
    assert "camera 'cam9', which cameras does not list" in joined
    assert set(card_titles(page)) == {"alice", "bob", "dave", "frank", "unknown-1", "unknown"}
    assert "Problems in the run folder" in page


def test_a_group_card_says_how_sure_its_grouping_is(tmp_path):
    summary = base_summary()
    summary["groups"]["unknown-1"]["grouping"] = {
        "tracks": 3,
        "weakest_link": 0.4812,
        "closest_other": 0.3125,
        "cut": 0.44,
    }
    summary["groups"]["unknown-2"] = entry({"cam1": span([(70.0, 75.0)], [9])})
    summary["groups"]["unknown-2"]["grouping"] = {
        "weakest_link": None,
        "cut": 0.44,
        "closest_other": 7,
    }
    summary["groups"]["unknown-3"] = entry({"cam1": span([(80.0, 85.0)], [10])})
    summary["groups"]["unknown-3"]["grouping"] = "sure"
    out = make_run(tmp_path, summary, store=False)
    problems = []
    page = write_report(out, problems=problems).read_text()
    cards = {
        c.split("</h3>")[0].rsplit(">", 1)[-1]: c for c in page.split('<section class="card')[1:]
    }
    assert "weakest link <b>0.48 (cut 0.44)</b>" in cards["unknown-1"]
    assert "closest other group <b>0.31</b>" in cards["unknown-1"]
    assert "grouping <b>one track</b>" in cards["unknown-2"]
    assert "closest other group" not in cards["unknown-2"]  # 7 is no cosine: named below, not shown
    assert "weakest link" not in cards["unknown-3"] and "weakest link" not in cards["alice"]
    joined = "\n".join(problems)
    assert (
        "groups['unknown-2'].grouping.closest_other: expected a cosine in [-1, 1], got 7" in joined
    )
    assert "groups['unknown-3'].grouping: expected an object, got 'sure'" in joined


@pytest.mark.parametrize(
    "content, message",
    [
        (None, "not found"),
        ("{not json", "not valid JSON"),
        ("[1, 2]", "expected a JSON object, got list"),
        (b"\xff\xfe\x00", "cannot be read"),
    ],
)
def test_unusable_summary_raises_naming_the_file(tmp_path, content, message):
    out = tmp_path / "run"
    out.mkdir()
    if isinstance(content, bytes):
        (out / "summary.json").write_bytes(content)
    elif content is not None:
        (out / "summary.json").write_text(content)
    with pytest.raises(ReportError, match=message) as info:
        write_report(out)
    assert str(out / "summary.json") in str(info.value)
    assert not (out / "report.html").exists()


def test_unfinished_run_says_so(tmp_path):
    summary = base_summary()
    summary["status"] = "interrupted"
    page = write_report(make_run(tmp_path, summary)).read_text()
    assert 'class="banner bad">Run status: <b>interrupted</b>' in page


def test_empty_run(tmp_path):
    summary = {"status": "running", "cameras": {"cam0": camera("/x.mp4")}, "identities": {}}
    page = write_report(make_run(tmp_path, summary, store=False)).read_text()
    assert card_titles(page) == []
    assert "People (0)" in page


# ------------------------------------------------------------------------------------------------
# atomic writing


def test_write_replaces_atomically_and_leaves_no_temporary(tmp_path, monkeypatch):
    out = make_run(tmp_path)
    (out / "report.html").write_text("old page")
    write_report(out)
    assert (out / "report.html").read_text().startswith("<!DOCTYPE html>")
    assert sorted(p.name for p in out.iterdir()) == ["report.html", "summary.json", "tracks.db"]

    def fail(*args):
        raise OSError(28, "No space left on device")

    (out / "report.html").write_text("old page")
    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(ReportError, match="report.html: cannot be written: No space left"):
        write_report(out)
    assert (out / "report.html").read_text() == "old page"
    assert sorted(p.name for p in out.iterdir()) == ["report.html", "summary.json", "tracks.db"]


def test_output_folder_that_cannot_be_written(tmp_path):
    out = make_run(tmp_path)
    (out / "report.html").mkdir()  # a folder in the way: the rename fails
    with pytest.raises(ReportError, match="report.html: cannot be written"):
        write_report(out)
    assert not [p for p in os.listdir(out) if p.startswith(".report.")]


# ------------------------------------------------------------------------------------------------
# the page in a real browser


def chromium_or_skip() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip(
        "no Chromium on PATH: install Debian's chromium package (.ci/run does when run as root) to "
        "check report.html in a real browser"
    )


def chromium(tmp_path, page, *args):
    cmd = [
        chromium_or_skip(),
        "--headless",
        "--disable-gpu",
        "--no-first-run",
        "--hide-scrollbars",
        "--force-device-scale-factor=1",
        f"--user-data-dir={tmp_path / 'chromium-profile'}",
        *args,
        page.as_uri(),
    ]
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        cmd.insert(1, "--no-sandbox")  # Chromium refuses to run as root with its sandbox
    proc = subprocess.run(cmd, capture_output=True, timeout=180)
    assert proc.returncode == 0, proc.stderr.decode(errors="replace")[-3000:]
    return proc


def colour_mask(img_bgr, colour_bgr, tol=14):
    return np.all(np.abs(img_bgr.astype(int) - np.array(colour_bgr)) <= tol, axis=-1)


@pytest.mark.slow
def test_page_in_headless_chromium(tmp_path):
    summary = hostile_summary()
    out = make_run(tmp_path, summary)
    page = write_report(out)
    # the DOM as the browser built it: every label is there as text, nothing injected
    dom_text = chromium(tmp_path, page, "--dump-dom").stdout.decode("utf-8")
    dom = Dom(dom_text)
    assert dom.tags("script") == []
    assert not any(k.startswith("on") for _, attrs in dom.elements for k in attrs)
    assert HOSTILE in card_titles(dom_text) and "alice" in card_titles(dom_text)
    assert len(dom.tags("img")) == 5

    # the rendering: one card on screen, its thumbnails and timeline bars where they belong
    summary = base_summary()
    summary["identities"] = {"alice": summary["identities"]["alice"]}
    summary["groups"] = {}
    summary["errors"] = []
    out2 = tmp_path / "one"
    out2.mkdir()
    (out2 / "summary.json").write_text(json.dumps(summary))
    shutil.copy(out / "tracks.db", out2 / "tracks.db")
    page2 = write_report(out2)
    shot = tmp_path / "report.png"
    chromium(tmp_path, page2, f"--screenshot={shot}", "--window-size=1200,1400")
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (1400, 1200)
    # alice's three thumbnails (solid green crops shown at 96 x 96)
    green = colour_mask(img, GREEN_BGR)
    n, _, stats, _ = cv2.connectedComponentsWithStats(green.astype(np.uint8))
    boxes = [s for s in stats[1:] if s[4] > 500]
    assert len(boxes) == 3, boxes
    assert all(abs(s[2] - 96) <= 3 and abs(s[3] - 96) <= 3 for s in boxes), boxes
    # the timeline: lane backgrounds (#eef1f5) and bars (#1f6fb4)
    lane = colour_mask(img, (0xF5, 0xF1, 0xEE), tol=3)
    bar = colour_mask(img, (0xB4, 0x6F, 0x1F), tol=6)
    rows = [y for y in range(img.shape[0]) if lane[y].sum() > 200]
    assert rows, "no timeline lane drawn"
    lanes = np.split(np.array(rows), np.where(np.diff(rows) > 1)[0] + 1)
    assert len(lanes) == 2  # cam0 and cam1
    # cam0: bars over 0-25 % and 50-75 % of the lane; cam1 over 8.3-16.7 %
    expect = [[(0.0, 0.25), (0.5, 0.75)], [(1 / 12, 2 / 12)]]
    for ys, want in zip(lanes, expect):
        y = int(ys[len(ys) // 2])
        track = np.where(lane[y] | bar[y])[0]
        x0, x1 = track.min(), track.max() + 1
        xs = np.where(bar[y])[0]
        runs = np.split(xs, np.where(np.diff(xs) > 1)[0] + 1)
        got = [((r[0] - x0) / (x1 - x0), (r[-1] + 1 - x0) / (x1 - x0)) for r in runs]
        assert len(got) == len(want), got
        for (a, b), (wa, wb) in zip(got, want):
            assert abs(a - wa) < 0.01 and abs(b - wb) < 0.01, (got, want)


def test_a_track_shows_its_crops_on_its_final_card_only(tmp_path):
    # track 7 was "unknown" online, then named alice: the summary lists it under both labels
    summary = base_summary()
    summary["identities"]["unknown"]["cameras"]["cam1"] = span([(10.0, 12.0)], [7])
    out = make_run(tmp_path, summary)
    page = write_report(out).read_text()
    unknown = page[page.index('<h2 id="unknown">') :]
    assert Dom(unknown).tags("img") == []
    alice = page[page.index("<h3>alice</h3>") : page.index("<h3>bob</h3>")]
    assert any("track 7" in a["alt"] for a in Dom(alice).tags("img"))


def test_unranked_crops_with_repeated_ranks_are_each_shown_once(tmp_path):
    out = make_run(tmp_path, store=False)
    write_store(
        out / "tracks.db",
        [("cam0", 1, "alice")],
        [("cam0", 1, 0, f, 0.1 * f, jpeg((0, 60 * f, 0))) for f in (1, 2, 3)],
    )
    imgs = Dom(build_report(out).html).tags("img")
    assert [re.search(r"frame (\d+)", a["alt"]).group(1) for a in imgs] == ["3", "2", "1"]
    # each figure holds its own crop (not one row fetched three times)
    crops = [a["src"] for a in imgs]
    assert crops == [
        "data:image/jpeg;base64," + base64.b64encode(jpeg((0, 60 * f, 0))).decode()
        for f in (3, 2, 1)
    ]


@pytest.mark.slow
def test_report_of_a_real_run_with_its_track_store(weights_dir, tmp_path):
    """60 frames of the hamilton clip through the job and the track store (no gallery: every face
    grouped); the page the batch pass writes has every label, and each card's crops are real JPEG
    faces of tracks that tracks.db gives that card's label."""
    from conftest import require_shared

    from jaxface.job.sinks import DirectorySink
    from jaxface.pipeline import FacePipeline
    from jaxface.run import run_with_store

    video = require_shared("data", "videos", "fr_short_hamilton_clip.mp4")
    pipe = FacePipeline(None, weights_dir)
    out = tmp_path / "run"
    report = run_with_store(pipe, [str(video)], DirectorySink(out), max_frames=60)
    assert report["status"] == "complete"
    assert (out / "report.html").is_file()  # written by the batch pass at the end of the job
    problems = []
    page = write_report(out, problems=problems).read_text(encoding="utf-8")
    assert problems == []
    summary = json.loads((out / "summary.json").read_text())
    labels = set(summary["identities"]) | set(summary.get("groups", {}))
    assert any(lab.startswith("unknown-") for lab in labels)
    assert sorted(card_titles(page)) == sorted(labels)
    con = sqlite3.connect(out / "tracks.db")
    final = {(c, t): i for c, t, i in con.execute("SELECT camera, track_id, identity FROM tracks")}
    con.close()
    shown = 0
    for card in re.split(r'<section class="card', page)[1:]:
        title = card_titles('<section class="card' + card)[0]
        for img in Dom(card).tags("img"):
            cam, tid = re.search(r"camera (.*), track (\d+)", img["alt"]).groups()
            assert final[(cam, int(tid))] == title
            crop = cv2.imdecode(
                np.frombuffer(base64.b64decode(img["src"].split(",", 1)[1]), np.uint8),
                cv2.IMREAD_COLOR,
            )
            assert crop is not None and min(crop.shape[:2]) >= 64
            shown += 1
    assert shown >= 1


def test_the_documented_module_gives_the_report_api():
    """docs/api.md documents ``from jaxface.report import write_report``: that module names the batch layer's."""
    import jaxface.report

    assert jaxface.report.write_report is write_report
    assert jaxface.report.build_report is build_report
    assert jaxface.report.ReportError is ReportError
