"""The vision-accuracy join (sim/demo/vision_accuracy.py): found, wrong associations, RMS."""

from __future__ import annotations

import math

import pytest

from sim.demo.vision_accuracy import (
    TruthCentroid,
    read_centroid_truth,
    target_order,
    vision_accuracy,
)

NAMES = ("red", "green")


def _truth(seq: int, red=(100.0, 50.0, 6.0, 1.0), green=(200.0, 50.0, 3.0, 1.0)):
    return [TruthCentroid(seq, "red", *red), TruthCentroid(seq, "green", *green)]


def test_errors_split_by_radius_and_rms_is_the_root_mean_square():
    truth = _truth(0) + _truth(1)
    records = [
        {"kind": "frame", "seq": 0, "centroids_px": [[100.3, 50.0], [200.0, 49.9]]},
        {"kind": "frame", "seq": 1, "centroids_px": [[99.9, 50.0], [200.0, 50.2]]},
    ]
    acc = vision_accuracy(records, truth, NAMES)
    assert acc.frames == 2 and acc.discs_shown == 4 and acc.discs_found == 4
    assert acc.wrong_associations == 0
    assert acc.rms_large_px == pytest.approx(math.sqrt((0.09 + 0.01) / 2))
    assert acc.rms_small_px == pytest.approx(math.sqrt((0.01 + 0.04) / 2))
    assert acc.max_error_px == pytest.approx(0.3)


def test_a_missing_disc_and_a_far_detection_are_counted_not_averaged():
    truth = _truth(5)
    records = [{"kind": "frame", "seq": 5, "centroids_px": [[None, None], [210.0, 50.0]]}]
    acc = vision_accuracy(records, truth, NAMES)
    assert acc.discs_shown == 2 and acc.discs_found == 0 and acc.frames_all_found == 0
    assert acc.wrong_associations == 1  # 10 px from its disc: another blob
    assert math.isnan(acc.rms_small_px) and acc.as_dict()["rms_px_radius_lt_4"] is None


def test_only_frames_showing_the_whole_pattern_are_scored(tmp_path):
    """A frame with a disc cut by the border (or too close to it, given the image size) is not
    asked for any disc; a frame without truth is not scored at all."""
    records = [{"kind": "frame", "seq": 3, "centroids_px": [[100.0, 50.0], [None, None]]},
               {"kind": "frame", "seq": 4, "centroids_px": [[0.0, 0.0], [0.0, 0.0]]}]
    cut = vision_accuracy(records, _truth(3, green=(639.0, 50.0, 3.0, 0.6)), NAMES)
    assert cut.frames == 0 and cut.discs_shown == 0 and cut.wrong_associations == 0
    near = _truth(3, green=(634.0, 50.0, 3.0, 1.0))  # 5 px from the edge: radius + 2 px
    assert vision_accuracy(records, near, NAMES).frames == 1
    assert vision_accuracy(records, near, NAMES, image_size=(640, 480)).frames == 0


def test_a_detection_where_the_stand_in_showed_no_disc_is_a_wrong_association(tmp_path):
    path = tmp_path / "centroids.csv"
    path.write_text("seq,exposure_us,target,u_px,v_px,radius_px,visible_fraction\n"
                    "7,280000,red,,,5.0,0.0\n7,280000,green,210.0,50.0,5.0,1.0\n")
    records = [{"kind": "frame", "seq": 7, "centroids_px": [[30.0, 40.0], [210.1, 50.0]]}]
    rows = read_centroid_truth(path)
    assert target_order(rows) == list(NAMES)
    acc = vision_accuracy(records, rows, NAMES)
    assert acc.wrong_associations == 1 and acc.frames == 0  # part of the pattern only


def test_a_record_with_the_wrong_number_of_targets_is_refused():
    with pytest.raises(ValueError, match="3 centroids for 2 targets"):
        vision_accuracy([{"seq": 0, "centroids_px": [[1, 1]] * 3}], _truth(0), NAMES)


def test_a_file_that_is_not_centroid_truth_is_refused_by_name(tmp_path):
    path = tmp_path / "centroids.csv"
    path.write_text("seq,name\n1,red\n")
    with pytest.raises(ValueError, match="not a centroid-truth file"):
        read_centroid_truth(path)
