"""SORT tracking in JAX: a batched, jit-compiled Kalman filter and assignment over camera streams.

Public API::

    config = tracking.SortConfig(max_age=1, min_hits=3, iou_threshold=0.3,
                                 max_tracks=64, max_detections=64)
    state = tracking.init_state(config, num_streams)
    # boxes_xyxy (S, D, 4), scores (S, D), valid (S, D) bool:
    state, out = tracking.step(config, state, boxes_xyxy, scores, valid)
    # a frame where the detector was skipped:
    state, out = tracking.predict_step(config, state)
    # F frames at once, inputs (F, S, D, ...), one lax.scan:
    outs = tracking.run_sequence(config, boxes_xyxy, scores, valid)

Behaviour: ``docs/SORT_BEHAVIOUR.md`` of the shared folder; details in ``docs/tracking.md``.
"""

from tracking.sort import (
    SortConfig,
    SortState,
    TrackOutputs,
    init_state,
    predict_step,
    run_sequence,
    run_sequence_with_state,
    step,
)

__all__ = [
    "SortConfig",
    "SortState",
    "TrackOutputs",
    "init_state",
    "predict_step",
    "run_sequence",
    "run_sequence_with_state",
    "step",
]
