"""The vision on a camera like a real one: the stand-in's realistic camera (motion blur,
rolling shutter, defocus, vignetting, white balance, sensor noise, a textured floor with
look-alikes of the targets' colours) through MJPEG, measured against the stand-in's truth
(companion/vision/accuracy_bench.py). The requirement: every disc found in >= 99.5 % of the
frames that show it, never a wrong association (a centroid more than 3 px from its disc),
and a centroid error <= 0.2 px RMS for discs of >= 4 px radius, <= 0.4 px below."""

from __future__ import annotations

from companion.vision.accuracy_bench import Case, measure_cases

# A subset of the bench's sweep cases: low and fast (the most blur), off the pattern with
# the look-alikes in view, and high (discs of 2-3 px radius).
CASES = (Case(0.9, 0.0, 2.0), Case(0.9, 1.5, 1.0), Case(1.5, 1.5, 2.0), Case(2.5, 0.0, 1.0),
         Case(4.0, 0.0, 2.0), Case(4.0, 1.5, 1.0))


def test_the_vision_meets_its_accuracy_on_the_realistic_camera():
    total, by_case = measure_cases(CASES)
    figures = total.figures()
    assert figures["frames"] >= 100, by_case  # the cases keep the pattern in view
    assert figures["n_r_ge_4"] >= 100 and figures["n_r_lt_4"] >= 100, figures
    assert figures["wrong_associations"] == 0, by_case
    assert figures["found_pct"] >= 99.5, by_case
    assert figures["rms_px_r_ge_4"] <= 0.2, by_case
    assert figures["rms_px_r_lt_4"] <= 0.4, by_case
