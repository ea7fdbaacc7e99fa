import dataclasses

import numpy as np

from evvo.sequence.calib import CameraCalibration
from evvo.tools.simulate.render import Renderer
from evvo.tools.simulate.scene import Scene
from evvo.tools.simulate.tracks import observe


def test_points_outside_the_view_are_not_folded_back_by_distortion():
    """With k1 = -0.39 a point far outside the view projects back into the image."""
    calib = CameraCalibration(
        "ovc/left",
        np.array([200.0, 200.0, 64.0, 48.0]),
        np.array([-0.39, 0.0, 0.0, 0.0]),
        (128, 96),
        np.eye(4),
    )
    renderer = Renderer(Scene([]), calib)
    outside = np.array([[1.5, 0.0, 1.0]])  # normalised radius 1.5, far past the corner (0.45)
    uv = calib.project(outside)[0]
    assert 0 <= uv[0] < 128, "the distortion folds it into the image"
    _, visible, _ = observe(renderer, outside, np.eye(4))
    assert not visible[0]
    inside = np.array([[0.1, 0.05, 1.0]])
    assert observe(renderer, inside, np.eye(4))[1][0]
    assert dataclasses.is_dataclass(calib)
