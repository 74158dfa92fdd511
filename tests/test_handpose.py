"""Hand pose descriptors against poses built by hand."""

import numpy as np
import pytest

from hodata import handpose


def _flat_hand(bend_pip_deg=0.0):
    """A right hand 0.5 m in front of the camera, palm facing it, fingers straight along their
    wrist -> MCP rays, pointing right in the image (for a right hand with the palm to the viewer
    and the fingers to the right, the thumb is below: +y)."""
    wrist = np.array([0.0, 0.0, 0.5])
    j = np.tile(wrist, (21, 1))
    for f, y in enumerate((0.03, 0.02, 0.0, -0.02, -0.04)):  # thumb .. little
        ray = np.array([0.03, y, 0.0])
        pts = [wrist + (1 + 0.7 * k) * ray for k in range(4)]
        if bend_pip_deg and f == 2:  # the middle finger bent at its PIP by the angle, towards +z
            a = np.radians(bend_pip_deg)
            for k in (2, 3):
                pts[k] = pts[1] + 0.7 * (k - 1) * 0.03 * np.array([np.cos(a), 0.0, np.sin(a)])
        j[1 + 4 * f:5 + 4 * f] = pts
    return j


def test_direction_and_palm_view_of_a_flat_hand():
    j = _flat_hand()
    az, el = handpose.hand_direction_deg(j)
    assert az == pytest.approx(90.0) and el == pytest.approx(0.0, abs=1e-9)  # pointing to the image's right
    # index below little: the right-hand normal (index - wrist) x (little - wrist) points to -z, at the camera
    assert handpose.palm_view_deg(j, "right") == pytest.approx(0.0, abs=1e-6)
    assert handpose.palm_view_deg(j, "left") == pytest.approx(180.0, abs=1e-6)
    up = j.copy()
    up[9] = [0.0, -0.05, 0.5]  # middle MCP straight above the wrist
    assert handpose.hand_direction_deg(up)[1] == pytest.approx(90.0)


def test_flexion_is_zero_for_straight_fingers_and_adds_bend_angles():
    assert handpose.finger_flexion_deg(_flat_hand()) == pytest.approx(0.0, abs=1e-6)
    # one finger bent by 60° at one joint: the mean over 5 fingers is 12°
    assert handpose.finger_flexion_deg(_flat_hand(60.0)) == pytest.approx(12.0, abs=1e-6)
    missing = _flat_hand()
    missing[3] = np.nan
    assert np.isnan(handpose.finger_flexion_deg(missing)) and np.isnan(handpose.hand_direction_deg(np.full((21, 3), np.nan))[0])
