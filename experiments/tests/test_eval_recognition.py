"""experiments/eval_recognition.py: the separation measure (Mann-Whitney AUC, ties counted half) on hand cases."""

import math

from experiments.eval_recognition import roc_auc


def test_roc_auc():
    assert roc_auc([0.9, 0.8], [0.1, 0.2]) == 1.0
    assert roc_auc([0.1], [0.9]) == 0.0
    assert roc_auc([0.5, 0.5], [0.5]) == 0.5
    assert roc_auc([0.9, 0.3], [0.5, 0.1]) == 0.75
    assert roc_auc([0.5, 0.4], [0.5, 0.4]) == 0.5
    assert math.isnan(roc_auc([], [0.1])) and math.isnan(roc_auc([0.1], []))
