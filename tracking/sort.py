"""SORT over a batch of streams: a fixed-capacity track table per stream and a pure, jitted step.

Every per-frame rule follows docs/SORT_BEHAVIOUR.md (written from the paper and that description,
never from the GPL reference code). Shapes: S streams, T track slots per stream (``max_tracks``), D
detection slots per frame (``max_detections``). Boxes are ``x1, y1, x2, y2`` pixels (``xyxy``)
everywhere.

Per frame and stream, :func:`step`:

1. ``frame_count += 1``;
2. predicts every live track (``age += 1``; ``hit_streak = 0`` if it missed the previous frame;
   ``time_since_update += 1``) and drops tracks whose predicted box has a NaN coordinate;
3. associates (:func:`tracking.assignment.associate`); detections that are non-finite or have a
   non-positive width or height are treated as invalid and counted (``invalid_detections``);
4. updates matched tracks (``time_since_update = 0``, ``hits += 1``, ``hit_streak += 1``);
5. removes tracks with ``time_since_update > max_age`` (these are never reported, so removing them
   before the births only frees their slots earlier than the reference's list would);
6. starts a track for every unmatched detection, in detection order, in the free slots in slot order
   (the k-th unmatched detection takes the k-th free slot); detections left without a slot are
   counted (``dropped_detections``) and the frame is flagged (``overflow``);
7. reports every live track with ``time_since_update < 1`` and
   (``hit_streak >= min_hits`` or ``frame_count <= min_hits``), with its box after the update.
"""

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from tracking import assignment, kalman

_DTYPES = ("float32", "float64")


def _check_int(name: str, value, minimum: int, maximum: int | None = None) -> None:
    legal = f"[{minimum}, {maximum}]" if maximum is not None else f">= {minimum}"
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(
            f"{name} must be an int {legal}, received {value!r} ({type(value).__name__})"
        )
    if value < minimum or (maximum is not None and value > maximum):
        raise ValueError(f"{name} must be an int {legal}, received {value}")


@dataclasses.dataclass(frozen=True)
class SortConfig:
    """SORT parameters and the static capacities of the track table (hashable: a static arg).

    Attributes: max_age: frames a track survives without a matched detection (reference 1).
        min_hits: consecutive matched frames before a track is reported (reference 3); during the
        first ``min_hits`` frames of a stream every matched or new track is reported. iou_threshold:
        minimum IoU of an accepted match, in [0, 1] (reference 0.3). max_tracks: T, track slots per
        stream. max_detections: D, detection slots per frame and stream. dtype: ``"float32"``
        (default) or ``"float64"`` for the filter and boxes. ``"float64"`` needs 64-bit JAX
        (``jax.config.update("jax_enable_x64", True)`` or ``with jax.enable_x64(True):``) and
        reproduces the reference's float64 output digit for digit.
    """

    max_age: int = 1
    min_hits: int = 3
    iou_threshold: float = 0.3
    max_tracks: int = 64
    max_detections: int = 64
    dtype: str = "float32"

    def __post_init__(self):
        _check_int("max_age", self.max_age, 0)
        _check_int("min_hits", self.min_hits, 0)
        _check_int("max_tracks", self.max_tracks, 1, 65536)
        _check_int("max_detections", self.max_detections, 1, 65536)
        threshold = self.iou_threshold
        if isinstance(threshold, bool) or not isinstance(threshold, int | float):
            raise ValueError(
                f"iou_threshold must be a float in [0, 1], received {threshold!r} "
                f"({type(threshold).__name__})"
            )
        if not 0.0 <= float(threshold) <= 1.0:
            raise ValueError(f"iou_threshold must be a float in [0, 1], received {threshold}")
        if self.dtype not in _DTYPES:
            raise ValueError(f"dtype must be one of {_DTYPES}, received {self.dtype!r}")


class SortState(NamedTuple):
    """Track tables of S streams with T slots each (a pytree; every leaf has the stream axis first).

    Attributes: mean: (S, T, 7) Kalman states ``[u, v, s, r, du, dv, ds]`` (centre, area, aspect,
        velocities). cov: (S, T, 4, 3) compact block-diagonal covariances (see
        :mod:`tracking.kalman`; :func:`tracking.kalman.covariance_7x7` expands them to (S, T, 7,
        7)). age: (S, T) int32 frames since birth. hits: (S, T) int32 matched frames. hit_streak:
        (S, T) int32 consecutive matched frames. time_since_update: (S, T) int32 frames since the
        last match (0: matched or born this frame). ids: (S, T) int32 track ids, 1-based and unique
        within a stream; 0 in never-used slots. alive: (S, T) bool, which slots hold a track.
        next_id: (S,) int32 id of the next new track. frame_count: (S,) int32 frames stepped
        (``predict_step`` does not count). dropped_detections: (S,) int32 detections, so far, that
        found no free track slot. overflow_frames: (S,) int32 frames, so far, in which a detection
        found no free slot. invalid_detections: (S,) int32 detections, so far, flagged valid but
        non-finite or of non-positive size, and ignored.
    """

    mean: jnp.ndarray
    cov: jnp.ndarray
    age: jnp.ndarray
    hits: jnp.ndarray
    hit_streak: jnp.ndarray
    time_since_update: jnp.ndarray
    ids: jnp.ndarray
    alive: jnp.ndarray
    next_id: jnp.ndarray
    frame_count: jnp.ndarray
    dropped_detections: jnp.ndarray
    overflow_frames: jnp.ndarray
    invalid_detections: jnp.ndarray


class TrackOutputs(NamedTuple):
    """What one step reports, per stream and track slot (S, T) unless noted.

    ``run_sequence`` stacks every field with a leading frame axis (F, ...).

    Attributes: boxes_xyxy: (S, T, 4) track boxes after this frame's update (prediction for
        unmatched tracks). ids: (S, T) int32 track ids (1-based per stream; the global identity is
        ``(stream, id)``). reported: (S, T) bool, the SORT output rule: the rows a MOTChallenge
        result file holds. det_index: (S, T) int32 detection slot (index along D) that updated or
        started the track this frame, -1 if none; use it to carry landmarks, embeddings or
        identities along tracks. scores: (S, T) score of that detection, 0 where ``det_index`` is
        -1. alive: (S, T) bool, slots that hold a track after this frame. is_new: (S, T) bool,
        tracks born this frame. dropped_detections: (S,) int32 detections of this frame that found
        no free slot. overflow: (S,) bool, this frame dropped a detection. invalid_detections: (S,)
        int32 detections of this frame flagged valid but unusable.
    """

    boxes_xyxy: jnp.ndarray
    ids: jnp.ndarray
    reported: jnp.ndarray
    det_index: jnp.ndarray
    scores: jnp.ndarray
    alive: jnp.ndarray
    is_new: jnp.ndarray
    dropped_detections: jnp.ndarray
    overflow: jnp.ndarray
    invalid_detections: jnp.ndarray


def _dtype(config: SortConfig):
    if config.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError(
            "SortConfig(dtype='float64') needs 64-bit JAX: call "
            "jax.config.update('jax_enable_x64', True) or run inside `with jax.enable_x64(True):`; "
            "received a float32-only JAX configuration"
        )
    return jnp.dtype(config.dtype)


def init_state(config: SortConfig, num_streams: int) -> SortState:
    """Empty track tables for ``num_streams`` streams.

    Args:
        config: the tracker configuration.
        num_streams: S >= 1.

    Returns:
        A :class:`SortState` with no live track, ids starting at 1 and zero counters.
    """
    _check_int("num_streams", num_streams, 1)
    dtype = _dtype(config)
    streams, tracks = num_streams, config.max_tracks
    # built on the host and placed with one transfer: eager jnp.zeros would compile a tiny program per field in
    # every process (about 10 ms each at start-up)
    int_zeros = np.zeros((streams, tracks), np.int32)
    stream_zeros = np.zeros((streams,), np.int32)
    host = SortState(
        mean=np.zeros((streams, tracks, 7), dtype),
        cov=np.zeros((streams, tracks, 4, 3), dtype),
        age=int_zeros,
        hits=int_zeros,
        hit_streak=int_zeros,
        time_since_update=int_zeros,
        ids=int_zeros,
        alive=np.zeros((streams, tracks), bool),
        next_id=np.ones((streams,), np.int32),
        frame_count=stream_zeros,
        dropped_detections=stream_zeros,
        overflow_frames=stream_zeros,
        invalid_detections=stream_zeros,
    )
    return jax.device_put(host)


def _reported(config: SortConfig, state: SortState) -> jnp.ndarray:
    """(T,) the SORT output rule on a single stream's counters."""
    warming_up = state.frame_count <= config.min_hits
    return (
        state.alive
        & (state.time_since_update < 1)
        & ((state.hit_streak >= config.min_hits) | warming_up)
    )


def _predict_tracks(state: SortState) -> SortState:
    """Kalman prediction of the live tracks of one stream; NaN boxes are dropped."""
    mean, cov = kalman.predict(state.mean, state.cov)
    alive = state.alive
    mean = jnp.where(alive[:, None], mean, state.mean)
    cov = jnp.where(alive[:, None, None], cov, state.cov)
    finite = ~jnp.any(jnp.isnan(kalman.state_to_xyxy(mean)), axis=-1)
    return state._replace(mean=mean, cov=cov, alive=alive & finite)


def _before_association(config: SortConfig, state: SortState, boxes_xyxy, valid):
    """Steps 1-3a of one stream (leaves without the stream axis, boxes (D, 4)): predict, IoU."""
    state = state._replace(frame_count=state.frame_count + 1)

    # 2. Predict.
    was_alive = state.alive
    missed_last = was_alive & (state.time_since_update > 0)
    state = state._replace(
        age=state.age + was_alive.astype(jnp.int32),
        hit_streak=jnp.where(missed_last, 0, state.hit_streak),
        time_since_update=state.time_since_update + was_alive.astype(jnp.int32),
    )
    state = _predict_tracks(state)
    predicted_xyxy = kalman.state_to_xyxy(state.mean)

    # 3. Associate. Unusable detections become invalid, and are counted.
    width = boxes_xyxy[:, 2] - boxes_xyxy[:, 0]
    height = boxes_xyxy[:, 3] - boxes_xyxy[:, 1]
    usable = jnp.all(jnp.isfinite(boxes_xyxy), axis=-1) & (width > 0) & (height > 0)
    invalid_count = jnp.sum(valid & ~usable, dtype=jnp.int32)
    valid = valid & usable
    unit_box = jnp.asarray([0.0, 0.0, 1.0, 1.0], boxes_xyxy.dtype)
    safe_boxes = jnp.where(valid[:, None], boxes_xyxy, unit_box)
    iou = assignment.iou_matrix(safe_boxes, predicted_xyxy)
    pair_valid = valid[:, None] & state.alive[None, :]
    return state, iou, pair_valid, safe_boxes, valid, invalid_count


def _after_association(
    config: SortConfig,
    state: SortState,
    safe_boxes,
    scores,
    valid,
    invalid_count,
    track_for_det,
    det_for_track,
):
    """Steps 4-7 of one stream: update, deaths, births, outputs."""
    num_tracks = config.max_tracks
    # 4.-6. Matched tracks update, old tracks die, unmatched detections start tracks. One gather
    # brings every slot its detection (matched or newborn) of this frame.
    matched = det_for_track >= 0
    matched_int = matched.astype(jnp.int32)
    time_since_update = jnp.where(matched, 0, state.time_since_update)
    alive = state.alive & (time_since_update <= config.max_age)

    # Births: the k-th unmatched detection takes the k-th free slot (scatters, O(T + D)).
    unmatched = valid & (track_for_det < 0)
    birth_rank = assignment.rank_of_true(unmatched)  # (D,)
    free = ~alive
    free_rank = assignment.rank_of_true(free)  # (T,)
    num_unmatched = jnp.sum(unmatched, dtype=jnp.int32)
    num_free = jnp.sum(free, dtype=jnp.int32)
    free_slots = (
        jnp.full((num_tracks,), num_tracks, jnp.int32)
        .at[jnp.where(free, free_rank, num_tracks)]
        .set(jnp.arange(num_tracks, dtype=jnp.int32), mode="drop")
    )
    target_slot = jnp.where(
        unmatched & (birth_rank < num_free),
        free_slots[jnp.clip(birth_rank, 0, num_tracks - 1)],
        num_tracks,
    )
    born_from = (
        jnp.full((num_tracks,), -1, jnp.int32)
        .at[target_slot]
        .set(jnp.arange(safe_boxes.shape[0], dtype=jnp.int32), mode="drop")
    )
    born = born_from >= 0
    det_index = jnp.where(matched, det_for_track, born_from)  # -1: neither

    measurement = kalman.xyxy_to_measurement(safe_boxes)  # (D, 4)
    per_det = jnp.concatenate([measurement, scores[:, None].astype(measurement.dtype)], axis=1)
    per_slot = per_det[jnp.clip(det_index, 0, None)]  # (T, 5)
    slot_measurement = per_slot[:, :4]
    updated_mean, updated_cov = kalman.update(state.mean, state.cov, slot_measurement)
    new_mean, new_cov = kalman.initiate(slot_measurement)
    mean = jnp.where(matched[:, None], updated_mean, jnp.where(born[:, None], new_mean, state.mean))
    cov = jnp.where(
        matched[:, None, None], updated_cov, jnp.where(born[:, None, None], new_cov, state.cov)
    )
    zeros = jnp.zeros((num_tracks,), jnp.int32)
    num_born = jnp.minimum(num_unmatched, num_free)
    dropped = num_unmatched - num_born
    state = state._replace(
        mean=mean,
        cov=cov,
        age=jnp.where(born, zeros, state.age),
        hits=jnp.where(born, zeros, state.hits + matched_int),
        hit_streak=jnp.where(born, zeros, state.hit_streak + matched_int),
        time_since_update=jnp.where(born, zeros, time_since_update),
        ids=jnp.where(born, state.next_id + free_rank, state.ids),
        alive=alive | born,
        next_id=state.next_id + num_born,
        dropped_detections=state.dropped_detections + dropped,
        overflow_frames=state.overflow_frames + (dropped > 0).astype(jnp.int32),
        invalid_detections=state.invalid_detections + invalid_count,
    )

    # 7. Output.
    det_score = jnp.where(det_index >= 0, per_slot[:, 4], 0.0)
    outputs = TrackOutputs(
        boxes_xyxy=kalman.state_to_xyxy(state.mean),
        ids=state.ids,
        reported=_reported(config, state),
        det_index=det_index,
        scores=det_score,
        alive=state.alive,
        is_new=born,
        dropped_detections=dropped,
        overflow=dropped > 0,
        invalid_detections=invalid_count,
    )
    return state, outputs


def _predict_one(config: SortConfig, state: SortState) -> tuple[SortState, TrackOutputs]:
    """Prediction-only frame of one stream (no detector output): see :func:`predict_step`."""
    state = _predict_tracks(state)
    num_tracks = config.max_tracks
    outputs = TrackOutputs(
        boxes_xyxy=kalman.state_to_xyxy(state.mean),
        ids=state.ids,
        reported=_reported(config, state),
        det_index=jnp.full((num_tracks,), -1, jnp.int32),
        scores=jnp.zeros((num_tracks,), state.mean.dtype),
        alive=state.alive,
        is_new=jnp.zeros((num_tracks,), bool),
        dropped_detections=jnp.zeros((), jnp.int32),
        overflow=jnp.zeros((), bool),
        invalid_detections=jnp.zeros((), jnp.int32),
    )
    return state, outputs


def _check_inputs(config: SortConfig, state: SortState, boxes_xyxy, scores, valid):
    num_streams = state.next_id.shape[0]
    expected = (num_streams, config.max_detections)
    shapes = {
        "boxes_xyxy": (jnp.shape(boxes_xyxy), expected + (4,)),
        "scores": (jnp.shape(scores), expected),
        "valid": (jnp.shape(valid), expected),
    }
    wrong = [
        f"{name}: expected {want}, received {tuple(got)}"
        for name, (got, want) in shapes.items()
        if tuple(got) != want
    ]
    if state.mean.shape[1:] != (config.max_tracks, 7):
        wrong.append(
            f"state.mean: expected (S, {config.max_tracks}, 7) for this config, "
            f"received {state.mean.shape}"
        )
    if wrong:
        raise ValueError(
            "tracking.step: wrong input shapes (S streams, D=max_detections): " + "; ".join(wrong)
        )


def _step_batch(config, state, boxes_xyxy, scores, valid):
    dtype = _dtype(config)
    _check_inputs(config, state, boxes_xyxy, scores, valid)
    boxes_xyxy = jnp.asarray(boxes_xyxy, dtype)
    scores = jnp.asarray(scores, dtype)
    valid = jnp.asarray(valid, bool)
    state, iou, pair_valid, safe_boxes, valid, invalid_count = jax.vmap(
        functools.partial(_before_association, config)
    )(state, boxes_xyxy, valid)
    track_for_det, det_for_track, _ = assignment.associate_streams(
        iou, pair_valid, config.iou_threshold
    )
    return jax.vmap(functools.partial(_after_association, config))(
        state, safe_boxes, scores, valid, invalid_count, track_for_det, det_for_track
    )


@functools.partial(jax.jit, static_argnums=0)
def step(
    config: SortConfig,
    state: SortState,
    boxes_xyxy: jnp.ndarray,
    scores: jnp.ndarray,
    valid: jnp.ndarray,
) -> tuple[SortState, TrackOutputs]:
    """Advance every stream by one frame with its detections (pure; jitted with ``config`` static).

    Call it on every frame, also on frames without detections (``valid`` all False), as the
    reference is called. It may be called inside another jitted function or ``lax.scan``.

    Args: config: the tracker configuration (static). state: the :class:`SortState` of S streams.
        boxes_xyxy: (S, D, 4) detection boxes ``x1, y1, x2, y2`` pixels, D =
        ``config.max_detections``. scores: (S, D) detection scores (carried into the outputs, not
        used by the filter). valid: (S, D) bool, which detection slots hold a detection. Valid boxes
        that are non-finite or have a non-positive width or height are ignored and counted in
        ``invalid_detections``.

    Returns:
        The new state and this frame's :class:`TrackOutputs` (S, T).

    Raises:
        ValueError: shapes inconsistent with ``config`` and ``state`` (at trace time).
    """
    return _step_batch(config, state, boxes_xyxy, scores, valid)


@functools.partial(jax.jit, static_argnums=0)
def predict_step(config: SortConfig, state: SortState) -> tuple[SortState, TrackOutputs]:
    """Advance every live track by one Kalman prediction, for frames where the detector is skipped.

    Choice (for ``--detect-every N``): only ``mean`` and ``cov`` change. ``frame_count``, ``age``,
    ``time_since_update`` and ``hit_streak`` are untouched, so skipped frames neither age tracks
    towards deletion nor count as misses; ``max_age`` and ``min_hits`` count detector frames. The
    next :func:`step` predicts once more and then associates, so after N - 1 skipped frames the
    tracks have been carried N frames forward at their estimated velocity. Tracks whose predicted
    box turns NaN are dropped, as in :func:`step`.

    Returns: The new state and :class:`TrackOutputs` with the predicted boxes; ``reported`` is the
        output rule on the unchanged counters (the tracks reported at the last detector frame that
        are still alive), ``det_index`` is -1 and ``is_new`` False everywhere.
    """
    _dtype(config)
    return jax.vmap(functools.partial(_predict_one, config))(state)


def hold_streams(stepped: SortState, previous: SortState, stream_mask: jnp.ndarray) -> SortState:
    """``stepped`` for the streams of ``stream_mask`` (S,) and ``previous`` for the others (pure, jittable).

    For a batch of streams that do not all have a frame at this step: a stream without one keeps its state, as
    when it is tracked alone and the frame is simply not there (the reference is called on the frames that
    exist), so its tracks neither age nor move while its companions are stepped.
    """
    mask = jnp.asarray(stream_mask, bool)

    def pick(new, old):
        return jnp.where(mask.reshape(mask.shape + (1,) * (new.ndim - 1)), new, old)

    return jax.tree.map(pick, stepped, previous)


def _run(config, state, boxes_xyxy, scores, valid):
    def body(carry, frame):
        return _step_batch(config, carry, *frame)

    return lax.scan(body, state, (boxes_xyxy, scores, valid))


_run_jit = jax.jit(_run, static_argnums=0)


def run_sequence(
    config: SortConfig,
    boxes_xyxy: jnp.ndarray,
    scores: jnp.ndarray,
    valid: jnp.ndarray,
    initial_state: SortState | None = None,
) -> TrackOutputs:
    """Track F frames of S streams in one jitted ``lax.scan``.

    Args:
        config: the tracker configuration (static).
        boxes_xyxy: (F, S, D, 4) detections ``x1, y1, x2, y2`` per frame and stream.
        scores: (F, S, D).
        valid: (F, S, D) bool; streams shorter than F are padded with all-invalid frames.
        initial_state: defaults to :func:`init_state` (fresh tracks, ids from 1).

    Returns:
        :class:`TrackOutputs` with every field stacked along a leading frame axis (F, S, T, ...).
        Use :func:`run_sequence_with_state` to also get the final state.
    """
    return run_sequence_with_state(config, boxes_xyxy, scores, valid, initial_state)[1]


def run_sequence_with_state(
    config: SortConfig,
    boxes_xyxy: jnp.ndarray,
    scores: jnp.ndarray,
    valid: jnp.ndarray,
    initial_state: SortState | None = None,
) -> tuple[SortState, TrackOutputs]:
    """:func:`run_sequence` that also returns the state after the last frame."""
    if jnp.ndim(boxes_xyxy) != 4:
        raise ValueError(
            "run_sequence: expected boxes_xyxy of shape (F, S, D, 4), "
            f"received {jnp.shape(boxes_xyxy)}"
        )
    if initial_state is None:
        initial_state = init_state(config, jnp.shape(boxes_xyxy)[1])
    return _run_jit(config, initial_state, boxes_xyxy, scores, valid)
