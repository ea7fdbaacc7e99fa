"""Lidar-like thinning of GT depth maps (tools/simulate/lidar_like.py)."""

import h5py
import numpy as np

from evvo.tools.simulate.lidar_like import DEPTH_KEY, thin_depth_file


def test_thinning_keeps_under_one_percent_of_the_maps_and_their_values(tmp_path):
    path = tmp_path / "x_depth_gt.h5"
    dense = np.random.default_rng(1).uniform(2.0, 9.0, (2, 360, 640)).astype(np.float32)
    with h5py.File(path, "w") as f:
        f[DEPTH_KEY] = dense
    share = thin_depth_file(path)
    with h5py.File(path) as f:
        thin = f[DEPTH_KEY][:]
    kept = np.isfinite(thin)
    assert 0.005 < share == kept[-1].mean() < 0.01
    assert np.array_equal(thin[kept], dense[kept]) and np.isinf(thin[~kept]).all()
    rows = np.flatnonzero(kept[0].any(axis=1))
    assert len(rows) == 3 * (360 // 12)  # 30 scan lines, each bent over 3 rows
