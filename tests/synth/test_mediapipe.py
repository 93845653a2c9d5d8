"""Realism check: mediapipe's pose detector finds the synthetic person (short: 3 frames)."""

import numpy as np
import pytest


@pytest.mark.slow
def test_mediapipe_detects_the_person(tmp_path):
    mp = pytest.importorskip("mediapipe")
    from cari4d.io.sequence import open_sequence
    from cari4d.synth import generate_sequence

    out = generate_sequence(tmp_path / "s", frames=12, seed=21, family="crate", interaction="lift_carry",
                            width=320, height=240)
    reader = open_sequence(out)
    hits = 0
    with mp.solutions.pose.Pose(static_image_mode=True, model_complexity=1) as pose:
        for t in (0, 6, 11):
            f = reader[t]
            res = pose.process(np.ascontiguousarray(f.rgb))
            if res.pose_landmarks is None:
                continue
            # The detection is on the person: the detected hips lie inside the human mask's box.
            ys, xs = np.nonzero(f.human_mask)
            lm = res.pose_landmarks.landmark
            hip = np.array([(lm[23].x + lm[24].x) / 2 * 320, (lm[23].y + lm[24].y) / 2 * 240])
            if xs.min() - 5 <= hip[0] <= xs.max() + 5 and ys.min() - 5 <= hip[1] <= ys.max() + 5:
                hits += 1
    assert hits >= 2, hits
