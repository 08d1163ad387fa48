"""Track lifecycle, padding, capacity overflow, predict-only frames and the absence of retracing.

Every scenario runs through the same small configuration and the same (F, S, D) shape, so the step
is compiled only a few times for the whole file.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tracking
from tracking import kalman

CONFIG = tracking.SortConfig(max_tracks=4, max_detections=3)
NUM_FRAMES, NUM_STREAMS = 12, 2


def make_batch(streams):
    """``streams[s][f]`` is a list of (x1, y1, x2, y2) for frame f + 1 (missing frames: no boxes).

    Returns boxes (F, S, D, 4) float32, scores (F, S, D), valid (F, S, D) for NUM_FRAMES frames.
    """
    shape = (NUM_FRAMES, NUM_STREAMS, CONFIG.max_detections)
    boxes = np.zeros(shape + (4,), np.float32)
    scores = np.zeros(shape, np.float32)
    valid = np.zeros(shape, bool)
    for s, frames in enumerate(streams):
        for f, frame_boxes in enumerate(frames):
            for d, box in enumerate(frame_boxes):
                boxes[f, s, d] = box
                scores[f, s, d] = 0.5 + 0.1 * d
                valid[f, s, d] = True
    return boxes, scores, valid


def run(streams):
    return jax.device_get(tracking.run_sequence(CONFIG, *make_batch(streams)))


def moving_box(frame, x0=100.0, speed=2.0):
    x = x0 + speed * frame
    return (x, 50.0, x + 40.0, 130.0)


def reported_ids(outputs, frame, stream):
    """Sorted ids reported in 1-based ``frame`` of ``stream``."""
    mask = outputs.reported[frame - 1, stream]
    return sorted(outputs.ids[frame - 1, stream][mask].tolist())


def test_warm_up_reporting_and_death():
    stream0 = [[moving_box(f)] for f in range(8)] + [[] for _ in range(4)]
    stream1 = [[] for _ in range(4)] + [[moving_box(f, x0=300.0)] for f in range(8)]
    out = run([stream0, stream1])
    # Stream 0: born at frame 1, reported on every frame while matched (frames 1-3 by the warm-up
    # rule frame_count <= min_hits, then by hit_streak >= 3).
    for frame in range(1, 9):
        assert reported_ids(out, frame, 0) == [1]
    assert out.is_new[0, 0].sum() == 1 and out.is_new[1:8, 0].sum() == 0
    # Frame 9: missed once, kept but not reported; frame 10: time_since_update 2 > max_age, removed.
    assert reported_ids(out, 9, 0) == [] and out.alive[8, 0].sum() == 1
    assert out.alive[9, 0].sum() == 0
    # Stream 1: born at frame 5, after the warm-up: reported once hit_streak reaches 3 (frame 8).
    for frame in (5, 6, 7):
        assert reported_ids(out, frame, 1) == []
    for frame in range(8, 13):
        assert reported_ids(out, frame, 1) == [1]  # ids are per stream, from 1
    # Each reported row carries the detection it was updated with.
    rows = out.reported[:, 0]
    assert np.all(out.det_index[:, 0][rows] == 0)
    np.testing.assert_allclose(out.scores[:, 0][rows], 0.5)


def test_reported_box_is_the_updated_state():
    out = run([[[moving_box(f)] for f in range(6)], []])
    # Birth: the box is the detection itself.
    np.testing.assert_allclose(
        out.boxes_xyxy[0, 0][out.reported[0, 0]][0], moving_box(0), atol=1e-3
    )
    # Later the filter lags slightly behind a box moving at constant speed, but stays within 2 px.
    later = out.boxes_xyxy[5, 0][out.reported[5, 0]][0]
    np.testing.assert_allclose(later, moving_box(5), atol=2.0)


def test_one_missed_frame_resets_the_streak_but_keeps_the_id():
    frames = [[moving_box(f)] for f in range(4)] + [[]] + [[moving_box(f)] for f in range(5, 12)]
    out = run([frames, []])
    assert reported_ids(out, 4, 0) == [1]
    assert reported_ids(out, 5, 0) == []  # missed: not reported, still alive
    assert out.alive[4, 0].sum() == 1
    # Matched again at frame 6 with hit_streak restarting at 1: reported from frame 8.
    assert reported_ids(out, 6, 0) == [] and reported_ids(out, 7, 0) == []
    for frame in range(8, 13):
        assert reported_ids(out, frame, 0) == [1]


def test_new_ids_follow_detection_order():
    boxes = [(0.0, 0.0, 10.0, 10.0), (100.0, 0.0, 110.0, 10.0), (200.0, 0.0, 210.0, 10.0)]
    out = run([[boxes], []])
    for det, expected_id in enumerate((1, 2, 3)):
        slot = int(np.flatnonzero(out.det_index[0, 0] == det)[0])
        assert out.ids[0, 0, slot] == expected_id and out.is_new[0, 0, slot]


def test_capacity_overflow_is_counted():
    near = [(0.0, 0.0, 10.0, 10.0), (100.0, 0.0, 110.0, 10.0), (200.0, 0.0, 210.0, 10.0)]
    far = [(500.0, 500.0, 510.0, 510.0), (600.0, 500.0, 610.0, 510.0), (700.0, 500.0, 710.0, 510.0)]
    # Frame 1: three tracks. Frame 2: three other detections, the old tracks survive one miss, and
    # only one of the four slots is free.
    out = run([[near, far], [near]])
    assert out.dropped_detections[1, 0] == 2 and bool(out.overflow[1, 0])
    assert out.dropped_detections[:, 1].sum() == 0 and not out.overflow[:, 1].any()
    born = out.is_new[1, 0]
    assert born.sum() == 1 and out.det_index[1, 0][born].tolist() == [0]  # the first unmatched one
    state, _ = tracking.run_sequence_with_state(CONFIG, *make_batch([[near, far], [near]]))
    assert state.dropped_detections.tolist() == [2, 0] and state.overflow_frames.tolist() == [1, 0]


def test_invalid_slots_never_match_and_bad_boxes_are_counted():
    box = moving_box(0)
    boxes, scores, valid = make_batch([[[box]] * 6, [[box]] * 6])
    # Stream 1, frames 2-6: the real box sits in a slot marked invalid, and the valid slots hold a
    # NaN box and a box of negative width.
    valid[1:6, 1, 0] = False
    boxes[1:6, 1, 1] = [np.nan, 0.0, 10.0, 10.0]
    boxes[1:6, 1, 2] = [50.0, 0.0, 40.0, 10.0]
    valid[1:6, 1, 1:] = True
    out = jax.device_get(tracking.run_sequence(CONFIG, boxes, scores, valid))
    assert out.invalid_detections[1:6, 1].tolist() == [2] * 5
    assert not np.any(out.det_index[1:6, 1] >= 0)  # nothing matched, nothing born
    assert out.alive[2, 1].sum() == 0  # the track died after two misses
    assert reported_ids(out, 6, 0) == [1]  # the other stream is unaffected


def test_streams_are_independent():
    good = [[moving_box(f)] for f in range(NUM_FRAMES)]
    chaos = [
        [(np.inf, 0.0, 5.0, 5.0), moving_box(f, x0=10.0, speed=30.0)] for f in range(NUM_FRAMES)
    ]
    alone = run([good, []])
    together = run([good, chaos])
    for field in tracking.TrackOutputs._fields:
        np.testing.assert_array_equal(getattr(alone, field)[:, 0], getattr(together, field)[:, 0])


def test_a_stream_without_a_frame_is_held_as_if_tracked_alone():
    """Stream 0 misses frames 4-5 (no frame at all, not just no detections) while stream 1 is stepped: with
    hold_streams its state and outputs after its next frames equal a run of stream 0 alone on the frames it had,
    and differ from stepping it with no detections (which ages its track)."""
    frames = [[moving_box(f)] for f in range(NUM_FRAMES)]
    boxes, scores, valid = make_batch([frames, frames])
    missing = {3, 4}
    state = held = tracking.init_state(CONFIG, NUM_STREAMS)
    for f in range(NUM_FRAMES):
        has_frame = np.array([f not in missing, True])
        stepped, _ = tracking.step(CONFIG, held, boxes[f], scores[f], valid[f] & has_frame[:, None])
        held = tracking.hold_streams(stepped, held, has_frame)
        state, _ = tracking.step(CONFIG, state, boxes[f], scores[f], valid[f] & has_frame[:, None])
    alone = tracking.init_state(CONFIG, 1)
    for f in (f for f in range(NUM_FRAMES) if f not in missing):
        alone, _ = tracking.step(CONFIG, alone, boxes[f, :1], scores[f, :1], valid[f, :1])
    for field in tracking.SortState._fields:
        np.testing.assert_array_equal(
            getattr(held, field)[:1], getattr(alone, field), err_msg=field
        )
    # stream 1 had every frame: holding never touched it
    for field in tracking.SortState._fields:
        np.testing.assert_array_equal(
            getattr(held, field)[1], getattr(state, field)[1], err_msg=field
        )
    # stepped without detections, stream 0 lost its track on the missed frames (max_age 1) and got a new id
    assert int(state.next_id[0]) > int(alone.next_id[0])


def test_run_sequence_equals_repeated_steps_and_no_retracing():
    streams = [
        [[moving_box(f), moving_box(f, x0=300.0)] for f in range(NUM_FRAMES)],
        [[moving_box(f, speed=-3.0)] * (f % 3) for f in range(NUM_FRAMES)],  # 0, 1, 2 detections
    ]
    boxes, scores, valid = make_batch(streams)
    expected = run(streams)
    state = tracking.init_state(CONFIG, NUM_STREAMS)
    before = tracking.step._cache_size()
    for f in range(NUM_FRAMES):
        state, out = tracking.step(CONFIG, state, boxes[f], scores[f], valid[f])
        out = jax.device_get(out)
        for field in tracking.TrackOutputs._fields:
            np.testing.assert_array_equal(
                getattr(out, field), getattr(expected, field)[f], err_msg=field
            )
    # Frames with 0 to 3 valid detections all reuse one compiled step.
    assert tracking.step._cache_size() - before <= 1


def test_jitted_caller_traces_once_for_any_detection_count():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def pipeline_step(state, boxes, scores, valid):
        return tracking.step(CONFIG, state, boxes, scores, valid)

    boxes, scores, valid = make_batch([[[moving_box(f)] * (f % 4) for f in range(NUM_FRAMES)], []])
    state = tracking.init_state(CONFIG, NUM_STREAMS)
    for f in range(NUM_FRAMES):  # 0, 1, 2, 3 valid detections
        state, _ = pipeline_step(state, boxes[f], scores[f], valid[f])
    assert int(state.frame_count[0]) == NUM_FRAMES


def test_predict_step_carries_tracks_without_aging_them():
    boxes, scores, valid = make_batch([[[moving_box(f, speed=5.0)] for f in range(NUM_FRAMES)], []])
    state, last = tracking.run_sequence_with_state(CONFIG, boxes, scores, valid)
    moved, out = tracking.predict_step(CONFIG, state)
    for name in ("age", "hits", "hit_streak", "time_since_update", "frame_count", "ids", "alive"):
        np.testing.assert_array_equal(getattr(moved, name), getattr(state, name), err_msg=name)
    slot = int(np.flatnonzero(state.alive[0])[0])
    expected_mean, _ = kalman.predict(state.mean[0, slot], state.cov[0, slot])
    np.testing.assert_allclose(moved.mean[0, slot], expected_mean, rtol=1e-6)
    assert float(moved.mean[0, slot, 0] - state.mean[0, slot, 0]) == pytest.approx(5.0, abs=0.5)
    np.testing.assert_array_equal(out.reported, last.reported[-1])
    assert np.all(np.asarray(out.det_index) == -1) and not np.any(out.is_new)
    # Many skipped frames in a row never delete a track.
    for _ in range(5):
        moved, out = tracking.predict_step(CONFIG, moved)
    assert bool(out.alive[0, slot]) and bool(out.reported[0, slot])


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"max_age": -1}, ["max_age", "-1", ">= 0"]),
        ({"min_hits": 2.5}, ["min_hits", "2.5", "int"]),
        ({"iou_threshold": 1.5}, ["iou_threshold", "1.5", "[0, 1]"]),
        ({"max_tracks": 0}, ["max_tracks", "0", "[1, 65536]"]),
        ({"max_detections": True}, ["max_detections", "True"]),
        ({"dtype": "float16"}, ["dtype", "float16", "float32"]),
    ],
)
def test_config_validation_names_argument_value_and_range(kwargs, words):
    with pytest.raises(ValueError) as error:
        tracking.SortConfig(**kwargs)
    for word in words:
        assert word in str(error.value)


def test_wrong_shapes_are_reported_with_expected_and_received():
    state = tracking.init_state(CONFIG, NUM_STREAMS)
    with pytest.raises(ValueError, match=r"boxes_xyxy: expected \(2, 3, 4\), received \(2, 5, 4\)"):
        tracking.step(
            CONFIG, state, jnp.zeros((2, 5, 4)), jnp.zeros((2, 3)), jnp.zeros((2, 3), bool)
        )


def test_float64_needs_x64():
    if jax.config.jax_enable_x64:
        pytest.skip("64-bit JAX is enabled in this process")
    with pytest.raises(ValueError, match="jax_enable_x64"):
        tracking.init_state(tracking.SortConfig(dtype="float64"), 1)
