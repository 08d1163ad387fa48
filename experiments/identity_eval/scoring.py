"""Scoring identities against per-frame face labels (pure Python / numpy, no models).

Rules (the paper's definitions, with the match rule of the upstream calibration):

* a reported box *matches* a labelled face when the box's centre lies inside the labelled box (edges included);
  YouTube Faces labels are loose squares around the face, so an IoU >= 0.5 rule would reject many correct
  detector boxes. When several reported boxes match, the one whose centre is nearest the label's centre is taken;
* per labelled face: **TP** the matched box carries the right name; **FP** (``wrong``) it carries another name of the
  gallery; **FN** no box matches (``missed``) or the matched box is ``unknown`` (``unknown``);
* every *named* reported box that is not the match of a labelled face is also an **FP** (``extra``): YouTube Faces
  labels only the clip's person, so a name on any other face (or a second box on the labelled one) is a claim the
  labels cannot support. Unknown unmatched boxes cost nothing. Metrics without these are reported as well
  (``labelled_only``);
* precision = TP / (TP + FP), recall = TP / (TP + FN), F = 2PR / (P + R), recognition rate = TP / faces
  (faces = TP + wrong + missed + unknown). An undefined ratio (0 / 0) is ``None``.
"""

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

UNKNOWN = "unknown"
OUTCOMES = ("tp", "wrong", "missed", "unknown")


@dataclass
class Prediction:
    """One reported face on one frame: box (x1, y1, x2, y2) in the labels' pixels and a name or 'unknown'."""

    box: tuple
    identity: str


def centre_inside(box, label_box) -> bool:
    cx = (box[0] + box[2]) / 2.0
    cy = (box[1] + box[3]) / 2.0
    return bool(label_box[0] <= cx <= label_box[2] and label_box[1] <= cy <= label_box[3])


def match_label(label_box, predictions: list[Prediction]) -> int | None:
    """Index of the prediction matched to the labelled face (centre inside, nearest centre first), or None."""
    best, best_d = None, np.inf
    lc = ((label_box[0] + label_box[2]) / 2.0, (label_box[1] + label_box[3]) / 2.0)
    for i, p in enumerate(predictions):
        if not centre_inside(p.box, label_box):
            continue
        d = np.hypot((p.box[0] + p.box[2]) / 2.0 - lc[0], (p.box[1] + p.box[3]) / 2.0 - lc[1])
        if d < best_d:
            best, best_d = i, d
    return best


def score_frame(
    label_box, person: str, predictions: list[Prediction]
) -> tuple[str, int, int | None]:
    """(outcome of the labelled face, number of extra named boxes, index of the matched prediction)."""
    k = match_label(label_box, predictions)
    if k is None:
        outcome = "missed"
    elif predictions[k].identity == UNKNOWN:
        outcome = "unknown"
    elif predictions[k].identity == person:
        outcome = "tp"
    else:
        outcome = "wrong"
    extra = sum(1 for i, p in enumerate(predictions) if i != k and p.identity != UNKNOWN)
    return outcome, extra, k


@dataclass
class Counts:
    tp: int = 0
    wrong: int = 0
    missed: int = 0
    unknown: int = 0
    extra: int = 0

    @property
    def faces(self) -> int:
        return self.tp + self.wrong + self.missed + self.unknown

    @property
    def fp(self) -> int:
        return self.wrong + self.extra

    @property
    def fn(self) -> int:
        return self.missed + self.unknown

    def __add__(self, other: "Counts") -> "Counts":
        return Counts(
            self.tp + other.tp,
            self.wrong + other.wrong,
            self.missed + other.missed,
            self.unknown + other.unknown,
            self.extra + other.extra,
        )

    def metrics(self) -> dict:
        return metrics(self.tp, self.fp, self.fn, self.faces)

    def to_json(self) -> dict:
        return {
            "faces": self.faces,
            "tp": self.tp,
            "fp": self.fp,
            "fn": self.fn,
            "fp_wrong": self.wrong,
            "fp_extra": self.extra,
            "fn_missed": self.missed,
            "fn_unknown": self.unknown,
            **self.metrics(),
            "labelled_only": metrics(self.tp, self.wrong, self.fn, self.faces),
        }


def _ratio(a: float, b: float):
    return None if b == 0 else a / b


def metrics(tp: int, fp: int, fn: int, faces: int) -> dict:
    p = _ratio(tp, tp + fp)
    r = _ratio(tp, tp + fn)
    f = None if p is None or r is None or p + r == 0 else 2 * p * r / (p + r)
    if p is not None and r is not None and p + r == 0:
        f = 0.0
    return {"precision": p, "recall": r, "f": f, "recognition_rate": _ratio(tp, faces)}


@dataclass
class ClipScore:
    counts: Counts
    outcomes: list[str] = field(default_factory=list)  # per labelled face, in frame order
    matched: list[int | None] = field(default_factory=list)


def score_clip(
    label_boxes, person: str, predictions_per_frame: list[list[Prediction]]
) -> ClipScore:
    """Score one clip: ``label_boxes`` (F, 4), ``predictions_per_frame`` F lists (a frame without predictions: [])."""
    if len(predictions_per_frame) != len(label_boxes):
        raise ValueError(
            f"{len(label_boxes)} labelled frames but predictions for {len(predictions_per_frame)}"
        )
    c = Counter()
    outcomes, matched = [], []
    extra = 0
    for box, preds in zip(label_boxes, predictions_per_frame):
        outcome, n_extra, k = score_frame(box, person, preds)
        c[outcome] += 1
        extra += n_extra
        outcomes.append(outcome)
        matched.append(k)
    counts = Counts(c["tp"], c["wrong"], c["missed"], c["unknown"], extra)
    return ClipScore(counts, outcomes, matched)


def score_all(
    clips_labels: list[tuple[np.ndarray, str]], predictions: list[list[list[Prediction]]]
) -> dict:
    """Score every clip; returns ``{"total": Counts, "clips": [ClipScore, ...]}``."""
    scores = [
        score_clip(boxes, person, preds)
        for (boxes, person), preds in zip(clips_labels, predictions)
    ]
    total = Counts()
    for s in scores:
        total = total + s.counts
    return {"total": total, "clips": scores}
