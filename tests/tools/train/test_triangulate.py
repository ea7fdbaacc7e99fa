import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evvo.errors import TrackingError
from evvo.tools.train.triangulate import reproject, triangulate_dlt


def test_dlt_is_exact_on_noise_free_data():
    rng = np.random.default_rng(0)
    T = np.tile(np.eye(4), (6, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.05, (6, 3))).as_matrix()
    T[:, :3, 3] = rng.normal(0, 0.3, (6, 3))
    point = np.array([0.4, -0.2, 5.0])
    xy = reproject(point, T)
    np.testing.assert_allclose(triangulate_dlt(xy, T), point, atol=1e-9)
    np.testing.assert_allclose(reproject(triangulate_dlt(xy, T), T), xy, atol=1e-12)
    with pytest.raises(TrackingError, match="two observations"):
        triangulate_dlt(xy[:1], T[:1])
