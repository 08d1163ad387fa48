"""The "who appeared where and when" accumulator of summary.json (jaxface.rundir.SummaryBuilder): track ids once per
identity and camera, whatever the number of tracks, also across a checkpoint's restore."""

import json

from jaxface.rundir import SummaryBuilder, TrackRow


def _row(frame, track_id, identity):
    return TrackRow(frame, track_id, (0.0, 0.0, 10.0, 10.0), 0.9, identity, 0.5)


def test_track_ids_are_listed_once_and_survive_a_restore():
    builder = SummaryBuilder()
    # an unenrolled crowd: 3,000 tracks on one camera, each seen on 3 frames, interleaved with a named person
    for frame in range(1, 1001):
        for k in range(3):
            builder.add("cam0", 25.0, _row(frame, 3 * (frame - 1) + k + 1, "unknown"))
            builder.add("cam0", 25.0, _row(frame, 3 * (frame - 1) + k + 1, "unknown"))
        builder.add("cam1", 25.0, _row(frame, 7, "ada"))
    saved = json.loads(json.dumps(builder.state()))  # what a checkpoint keeps
    restored = SummaryBuilder()
    restored.restore(saved)
    for b in (builder, restored):  # the next frame repeats an old track and adds a new one
        b.add("cam0", 25.0, _row(1001, 5, "unknown"))
        b.add("cam0", 25.0, _row(1001, 3001, "unknown"))
    for b in (builder, restored):
        out = b.to_json({"cam0": 25.0, "cam1": 25.0})
        assert out["unknown"]["cameras"]["cam0"]["track_ids"] == list(range(1, 3002))
        assert out["unknown"]["cameras"]["cam0"]["frames"] == 1001
        assert out["ada"]["cameras"]["cam1"]["track_ids"] == [7]
        assert out["ada"]["cameras"]["cam1"]["time_ranges_s"] == [[0.0, 40.0]]
    assert builder.to_json({}) == restored.to_json({})
