"""MOT metrics and the parity comparison of tracking.metrics on hand-made cases."""

import numpy as np
import pytest

from tracking.metrics import compare_to_reference, evaluate


def rows(*entries):
    """(frame, id, left, top, width, height) tuples -> MOTChallenge rows."""
    return np.array([list(e) + [1, -1, -1, -1] for e in entries], dtype=np.float64)


def box(frame, track_id, left=0.0):
    return (frame, track_id, left, 0.0, 10.0, 10.0)


def test_perfect_tracker():
    gt = rows(*(box(f, 1) for f in range(1, 5)), *(box(f, 2, 50.0) for f in range(1, 5)))
    hyp = gt.copy()
    hyp[:, 1] += 100  # ids need not agree
    m = evaluate(gt, hyp)
    assert (m["mota"], m["idf1"], m["idsw"], m["fp"], m["fn"]) == (1.0, 1.0, 0, 0, 0)
    assert m["motp"] == pytest.approx(0.0)


def test_identity_switch():
    gt = rows(*(box(f, 1) for f in range(1, 5)))
    hyp = rows(box(1, 10), box(2, 10), box(3, 20), box(4, 20))
    m = evaluate(gt, hyp)
    assert m["idsw"] == 1 and m["mota"] == pytest.approx(0.75)
    assert m["idtp"] == 2 and m["idf1"] == pytest.approx(0.5)


def test_continuity_is_preferred_over_a_better_overlap():
    gt = rows(box(1, 1), box(2, 1))
    # Frame 2: hypothesis 10 still overlaps (IoU 0.67 after a 2 px shift), 20 overlaps exactly.
    hyp = rows(box(1, 10), (2, 10, 2.0, 0.0, 10.0, 10.0), box(2, 20))
    m = evaluate(gt, hyp)
    assert (m["idsw"], m["fp"], m["fn"], m["tp"]) == (0, 1, 0, 2)
    assert m["mota"] == pytest.approx(0.5)


def test_switch_counts_against_the_last_match_even_after_a_gap():
    gt = rows(box(1, 1), box(2, 1), box(3, 1))
    hyp = rows(box(1, 10), box(3, 20))  # frame 2 missed, then a new hypothesis
    m = evaluate(gt, hyp)
    assert (m["idsw"], m["fn"], m["fp"]) == (1, 1, 0)


def test_overlap_below_half_is_no_match():
    gt = rows(box(1, 1))
    hyp = rows((1, 5, 6.0, 0.0, 10.0, 10.0))  # IoU 4/16 = 0.25
    m = evaluate(gt, hyp)
    assert (m["tp"], m["fp"], m["fn"]) == (0, 1, 1) and m["mota"] == pytest.approx(-1.0)


def test_ignored_ground_truth_rows_are_dropped():
    gt = rows(box(1, 1), box(1, 2, 50.0))
    gt[1, 6] = 0  # MOT16+ "ignore" flag
    m = evaluate(gt, rows(box(1, 7)))
    assert m["num_gt"] == 1 and m["mota"] == 1.0


def test_parity_up_to_id_relabelling():
    reference = rows(box(1, 5), box(1, 6, 50.0), box(2, 5, 1.0), box(2, 6, 51.0))
    ours = reference.copy()
    ours[:, 1] = np.where(ours[:, 1] == 5, 1, 2)
    report = compare_to_reference(ours, reference)
    assert report["identical"] and report["max_abs_deviation"] == 0.0 and report["ids"] == 2


def test_parity_reports_deviation_conflicts_and_count_differences():
    reference = rows(box(1, 5), box(1, 6, 50.0), box(2, 5, 1.0), box(2, 6, 51.0), box(3, 6, 52.0))
    ours = reference.copy()
    ours[2, 2] += 0.01  # frame 2: last digit off
    report = compare_to_reference(ours, reference)
    assert report["frames_with_different_coordinates"] == [2]
    assert report["max_abs_deviation"] == pytest.approx(0.01) and report["differing_values"] == 1
    swapped = reference.copy()
    swapped[2:4, 1] = [6, 5]  # frame 2: the ids trade places: not one bijection
    assert compare_to_reference(swapped, reference)["id_conflicts"]
    report = compare_to_reference(reference[:-1], reference)
    assert report["frames_with_different_counts"] == [3] and not report["identical"]


def test_the_command_line_scores_files_and_compares_with_a_reference(tmp_path, capsys):
    import json

    from tracking.metrics import main

    def write(name, table):
        path = tmp_path / name
        np.savetxt(path, table, fmt="%g", delimiter=",")
        return str(path)

    gt = write("gt.txt", rows(*(box(f, 1) for f in range(1, 5))))
    good = write("good.txt", rows(*(box(f, 7) for f in range(1, 5))))
    switch = write("switch.txt", rows(box(1, 10), box(2, 10), box(3, 20), box(4, 20)))
    assert main(["--gt", gt, good, switch, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report[good]["mota"] == 1.0 and report[switch]["idsw"] == 1
    assert main(["--gt", gt, good]) == 0
    table = capsys.readouterr().out
    assert "MOTA" in table and "100.00" in table
    assert main(["--reference", good, switch]) == 0
    assert "identical=False" in capsys.readouterr().out
    assert main(["--reference", gt, good]) == 0
    assert "identical=True" in capsys.readouterr().out
