"""tracking.stitch: matching the tracks of consecutive time segments over their overlap, merged ids, comparison
with one run of the whole stream (synthetic tracks, and SORT on a MOT15 sequence cut into segments)."""

import numpy as np
import pytest

from tracking.stitch import (
    Part,
    TrackRows,
    chain_parts,
    compare_tracks,
    merge_rows,
    stitch_tracks,
)


def _track(tid, frames, x0, dx=2.0, y=10.0, size=20.0):
    frames = np.asarray(list(frames))
    x = x0 + dx * frames
    boxes = np.stack([x, np.full_like(x, y), x + size, np.full_like(x, y + size)], axis=1)
    return frames, np.full(len(frames), tid), boxes


def _rows(*tracks):
    return TrackRows.of(
        np.concatenate([t[0] for t in tracks]),
        np.concatenate([t[1] for t in tracks]),
        np.concatenate([t[2] for t in tracks]),
    )


def test_the_later_segments_tracks_continue_the_earlier_ones_they_overlap():
    # earlier segment: frames 0-59, objects A (id 1) and B (id 2) far apart; later segment: frames 50-99, the same
    # objects under other ids, plus a newcomer (id 9) born after the boundary
    earlier = _rows(_track(1, range(0, 60), 0), _track(2, range(0, 60), 0, y=200))
    later = _rows(
        _track(7, range(50, 100), 0, y=200),
        _track(3, range(50, 100), 0),
        _track(9, range(70, 100), 400),
    )
    result = stitch_tracks(earlier, later, (50, 60))
    assert result.mapping == {3: 1, 7: 2}
    assert result.matched_frames == {3: 10, 7: 10}
    assert result.unmatched_earlier == ()
    assert result.unmatched_later == ()  # 9 has no row in the window

    parts = [Part(earlier, 0, 0, 60), Part(later, 50, 60, None)]
    chain = chain_parts(parts)
    assert chain.id_maps[0] == {1: 1, 2: 2}  # the first segment keeps its ids
    assert chain.id_maps[1] == {
        3: 1,
        7: 2,
        9: 3,
    }  # continued ids carry over; the newcomer gets the next id
    merged = merge_rows(parts, chain)
    assert sorted(set(merged.ids.tolist())) == [1, 2, 3]
    assert (
        len(merged.frames) == 2 * 60 + 2 * 40 + 30
    )  # own rows only: no frame of the overlap twice
    # identical to the whole stream under one id per object: no id switch added
    whole = _rows(
        _track(1, range(0, 100), 0),
        _track(2, range(0, 100), 0, y=200),
        _track(3, range(70, 100), 400),
    )
    cmp = compare_tracks(whole, merged)
    assert cmp["added_id_switches"] == 0 and cmp["id_joins"] == {}
    assert cmp["only_reference"] == cmp["only_other"] == 0


def test_pairs_need_enough_overlapping_frames_and_each_track_is_used_once():
    earlier = _rows(_track(1, range(0, 60), 0))
    # two later tracks on A: 5 follows it for 8 frames of the window, 6 only for 1 frame
    later = _rows(_track(5, range(52, 60), 0), _track(6, range(59, 60), 0.5))
    result = stitch_tracks(earlier, later, (50, 60))
    assert result.mapping == {5: 1}
    assert result.unmatched_later == (6,)
    # one common frame is below min_frames=2: not joined
    assert stitch_tracks(earlier, _rows(_track(6, range(59, 60), 0)), (50, 60)).mapping == {}
    assert stitch_tracks(
        earlier, _rows(_track(6, range(59, 60), 0)), (50, 60), min_frames=1
    ).mapping == {6: 1}
    # boxes that overlap less than the IoU threshold are never joined
    shifted = _rows(_track(4, range(50, 60), 15))
    assert stitch_tracks(earlier, shifted, (50, 60)).mapping == {}


def test_row_order_does_not_change_the_result():
    earlier = _rows(
        _track(1, range(0, 60), 0), _track(2, range(0, 60), 8)
    )  # two overlapping objects
    later = _rows(_track(3, range(50, 90), 0), _track(4, range(50, 90), 8))
    perm = np.random.default_rng(0).permutation(len(later.frames))
    shuffled = TrackRows.of(later.frames[perm], later.ids[perm], later.boxes[perm])
    a = stitch_tracks(earlier, later, (50, 60))
    b = stitch_tracks(earlier, shuffled, (50, 60))
    assert a.mapping == b.mapping == {3: 1, 4: 2}


def test_a_missing_segment_breaks_the_chain_and_ids_stay_unique():
    first = _rows(_track(1, range(0, 50), 0), _track(4, range(10, 50), 0, y=100))
    third = _rows(_track(1, range(90, 150), 200))
    parts = [Part(first, 0, 0, 50), None, Part(third, 90, 100, None)]
    chain = chain_parts(parts)
    assert chain.id_maps[1] is None
    assert chain.id_maps[2] == {1: 5}  # never 1 again: ids of the camera stay unique
    assert chain.boundaries[-1]["after_gap"] is True


def test_bad_arguments_are_clear_errors():
    rows = _rows(_track(1, range(0, 10), 0))
    with pytest.raises(ValueError, match="iou_threshold"):
        stitch_tracks(rows, rows, (0, 10), iou_threshold=0.0)
    with pytest.raises(ValueError, match="min_frames"):
        stitch_tracks(rows, rows, (0, 10), min_frames=0)
    with pytest.raises(ValueError, match="contiguous"):
        chain_parts([Part(rows, 0, 0, 10), Part(rows, 5, 12, None)])
    with pytest.raises(ValueError, match="one each per row"):
        TrackRows.of([1, 2], [1], np.zeros((2, 4)))


def test_compare_counts_the_id_switches_a_stitch_would_add():
    whole = _rows(_track(1, range(0, 40), 0))
    broken = _rows(_track(1, range(0, 20), 0), _track(2, range(20, 40), 0))
    cmp = compare_tracks(
        whole, broken, reference_labels=["a"] * 40, other_labels=["a"] * 20 + ["b"] * 20
    )
    assert cmp["added_id_switches"] == 1 and cmp["id_splits"] == {1: [1, 2]}
    assert cmp["label_differences"] == 20 and cmp["label_difference_frames"][0] == 20


def _sort_rows(config, boxes, scores, valid, frame0):
    """SORT over frames [frame0, frame0 + F) of one stream, one jitted step per frame (one compilation for every
    segment length): reported (frames, ids, boxes), frames 1-based."""
    import jax

    import tracking

    state = tracking.init_state(config, 1)
    frames, ids, out_boxes = [], [], []
    for f in range(boxes.shape[0]):
        state, out = tracking.step(config, state, boxes[f], scores[f], valid[f])
        out = jax.device_get(out)
        t = np.flatnonzero(out.reported[0])
        frames += [frame0 + f + 1] * len(t)
        ids += out.ids[0, t].tolist()
        out_boxes.append(out.boxes_xyxy[0, t])
    return TrackRows.of(frames, ids, np.concatenate(out_boxes))


def test_sort_on_a_mot15_sequence_cut_into_segments_adds_under_one_id_switch_per_boundary(shared):
    """TUD-Stadtmitte (179 frames) in segments of 60 frames with 15 frames of overlap: every row of the whole run is
    there, and stitching adds fewer id switches than boundaries."""
    import tracking
    from tracking.motio import pad_sequences, read_detections

    det = read_detections(shared("data", "mot15", "TUD-Stadtmitte", "det.txt"))
    d = -(-det.max_detections_per_frame // 8) * 8
    boxes, scores, valid = pad_sequences([det], d)
    config = tracking.SortConfig(max_tracks=32, max_detections=d, dtype="float32")
    whole = _sort_rows(config, boxes, scores, valid, 0)
    total, n, k = boxes.shape[0], 60, 15
    parts = []
    for own_start in range(0, total, n):
        start = max(0, own_start - k)
        stop = min(total, own_start + n)
        rows = _sort_rows(config, boxes[start:stop], scores[start:stop], valid[start:stop], start)
        parts.append(Part(rows, start + 1, own_start + 1, None if stop == total else stop + 1))
    chain = chain_parts(parts)
    merged = merge_rows(parts, chain)
    cmp = compare_tracks(whole, merged)
    boundaries = len(parts) - 1
    assert boundaries == 2
    assert cmp["added_id_switches"] < boundaries
    # rows can differ only right after a boundary (a track reborn in the overlap may be confirmed a frame later)
    for f in cmp["only_reference_frames"] + cmp["only_other_frames"]:
        assert any(0 <= f - (p.own_start) < k for p in parts[1:]), f
    assert cmp["matched"] >= 0.99 * len(whole.frames)
