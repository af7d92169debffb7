"""One box descriptor for segments and objects: the gravity-aligned box, whose ``h`` is the height."""

from __future__ import annotations

import numpy as np

from service.descriptor import box_descriptor
from service.mapping import geometry as mapping_geometry
from service.pipeline import geometry as pipeline_geometry


def _grid_box(
    sides: tuple[float, float, float], yaw: float, centre: tuple[float, float, float]
) -> np.ndarray:
    g = [np.linspace(-s / 2, s / 2, max(3, round(s * 20) + 1)) for s in sides]
    local = np.stack(np.meshgrid(*g, indexing="ij"), axis=-1).reshape(-1, 3)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return (local @ R.T + np.asarray(centre)).astype(np.float32)


def test_segments_and_objects_share_one_descriptor_whose_h_is_the_height() -> None:
    assert pipeline_geometry.descriptor is box_descriptor is mapping_geometry.descriptor
    # A tall, thin object (a bottle): a PCA box sorted by size would call its 0.2 m side "h".
    tall = _grid_box((0.3, 0.2, 1.0), yaw=0.4, centre=(1.0, 2.0, 0.5))
    d = box_descriptor(tall)
    np.testing.assert_allclose(d[:3], [1.0, 2.0, 0.5], atol=1e-5)
    np.testing.assert_allclose(d[6:9], [0.3, 0.2, 1.0], atol=1e-5)  # l >= w horizontal, h the height
    np.testing.assert_allclose([d[9], d[10]], [1.0, 0.3 * 0.2 * 1.0], rtol=1e-4)
