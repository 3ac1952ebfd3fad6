"""Camera (`diffhead.sim.camera`): the pinhole intrinsics refuse values that are not finite,
positive or whole where they must be."""

from __future__ import annotations

import math

import pytest

from diffhead.sim import Camera


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"fx": math.inf}, "fx must be a finite number"),
        ({"cx": math.nan}, "cx must be a finite number"),
        ({"width": 640.7}, "width must be an int, got 640.7"),
        ({"height": 480.0}, "height must be an int"),
        ({"fy": 0.0}, "focal lengths must be positive"),
    ],
)
def test_camera_refuses_inf_nan_and_fractional_values(changes, match):
    with pytest.raises(ValueError, match=match):
        Camera(**changes)
