"""fitting.labeller.av_frames: the A/V check reads trusted frames with their own depth fit."""

import numpy as np

from fitting.labeller import av_frames


def test_interpolated_and_untrusted_frames_are_left_out() -> None:
    # the labeller's own source strings (fitting/labeller.py): a depth fit, one re-fitted
    # with landmarks, an interpolated frame, one with gaze, and a frame never fitted
    sources = ["depth", "depth+landmarks (d3)", "interp(d3,d4)+landmarks+gaze",
               "depth+gaze", "none", "interp(d4,d5)"]  # fmt: skip
    trusted = np.array([True, True, True, False, False, True])
    np.testing.assert_array_equal(
        av_frames(sources, trusted), [True, True, False, False, False, False]
    )
