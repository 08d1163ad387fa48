"""Parity with the reference SORT output on the 11 MOT15 training sequences, and equal MOT metrics.

The sequences run through the command (``python -m tracking``) exactly as a user runs them: all
files as one batch of 11 streams.
"""

import os

import pytest
from conftest import require_shared

from tracking.__main__ import main
from tracking.metrics import compare_to_reference, evaluate
from tracking.motio import read_mot_rows

NUM_SEQUENCES = 11


def _sequences():
    root = require_shared("data", "mot15")
    names = sorted(
        name for name in os.listdir(root) if os.path.isfile(os.path.join(root, name, "det.txt"))
    )
    return root, names


def _run(tmp_path_factory, dtype):
    root, names = _sequences()
    out = tmp_path_factory.mktemp(f"sort_{dtype}")
    paths = [os.path.join(root, name, "det.txt") for name in names]
    assert main([*paths, "--out", str(out), "--dtype", dtype]) == 0
    return root, names, out


@pytest.fixture(scope="module")
def float64_outputs(tmp_path_factory):
    return _run(tmp_path_factory, "float64")


def _parity(root, names, out):
    return {
        name: compare_to_reference(
            read_mot_rows(os.path.join(out, f"{name}.txt")),
            read_mot_rows(os.path.join(root, name, "reference_sort.txt")),
        )
        for name in names
    }


@pytest.mark.slow
def test_float64_output_equals_reference_on_every_sequence(float64_outputs):
    root, names, out = float64_outputs
    assert len(names) == NUM_SEQUENCES
    for name, report in _parity(root, names, out).items():
        assert report["rows"] == report["reference_rows"], name
        assert report["frames_with_different_counts"] == [], name
        assert report["id_conflicts"] == [], name
        assert report["frames_with_different_coordinates"] == [], name
        assert report["max_abs_deviation"] == 0.0 and report["identical"], name


@pytest.mark.slow
@pytest.mark.parametrize("sequence", ["TUD-Campus", "TUD-Stadtmitte"])
def test_mot_metrics_equal_the_reference_output(float64_outputs, sequence):
    root, _, out = float64_outputs
    gt = read_mot_rows(os.path.join(root, sequence, "gt.txt"))
    ours = evaluate(gt, read_mot_rows(os.path.join(out, f"{sequence}.txt")))
    reference = evaluate(gt, read_mot_rows(os.path.join(root, sequence, "reference_sort.txt")))
    assert ours == reference
    assert 0.5 < ours["mota"] < 0.8 and 0.5 < ours["idf1"] < 0.8  # SORT's usual range on TUD


@pytest.mark.slow
def test_float32_differs_at_most_in_the_last_printed_digit(tmp_path_factory):
    """float32: the same rows, frames and ids; some coordinates one unit off in the 2nd decimal.

    float32 spacing is 6e-5 near 1000 px, so about 0.2 % of printed values sit close enough to a
    rounding boundary to print differently (measured: 268 of 112,812 values; docs/tracking.md).
    """
    root, names, out = _run(tmp_path_factory, "float32")
    total_values = differing = 0
    for name, report in _parity(root, names, out).items():
        assert report["rows"] == report["reference_rows"], name
        assert report["frames_with_different_counts"] == [], name
        assert report["id_conflicts"] == [], name
        assert report["max_abs_deviation"] <= 0.01 + 1e-9, name
        total_values += 4 * report["rows"]
        differing += report["differing_values"]
    assert differing <= 0.005 * total_values
