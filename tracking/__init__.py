"""SORT tracking in JAX: a batched, jit-compiled Kalman filter and assignment over camera streams.

Public API::

    config = tracking.SortConfig(max_age=1, min_hits=3, iou_threshold=0.3,
                                 max_tracks=64, max_detections=64)
    state = tracking.init_state(config, num_streams)
    # boxes_xyxy (S, D, 4), scores (S, D), valid (S, D) bool:
    state, out = tracking.step(config, state, boxes_xyxy, scores, valid)
    # a frame where the detector was skipped:
    state, out = tracking.predict_step(config, state)
    # streams without a frame this step keep their state (mask (S,) bool: the streams that had one):
    state = tracking.hold_streams(state, previous_state, mask)
    # F frames at once, inputs (F, S, D, ...), one lax.scan:
    outs = tracking.run_sequence(config, boxes_xyxy, scores, valid)

Behaviour: ``docs/SORT_BEHAVIOUR.md`` of the shared folder; details in ``docs/tracking.md``.
"""

# The names below live in tracking.sort (which imports JAX) and are imported on first use, so that
# ``python -m tracking --help``, argument errors and ``tracking.motio`` do not pay for importing JAX.
_SORT_NAMES = (
    "SortConfig",
    "SortState",
    "TrackOutputs",
    "hold_streams",
    "init_state",
    "predict_step",
    "run_sequence",
    "run_sequence_with_state",
    "step",
)

__all__ = list(_SORT_NAMES)


def __getattr__(name):
    if name in _SORT_NAMES:
        from tracking import sort

        value = getattr(sort, name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'tracking' has no attribute {name!r}")


def __dir__():
    return sorted({*globals(), *_SORT_NAMES})
