"""The backend's compiled camera model against edgepose.proto.camera, the model the sensors use."""
import numpy as np
import pytest
from edgepose.backend.camera_jit import normalised_to_pixel
from edgepose.proto.camera import normalised_to_pixels


@pytest.mark.parametrize("dist", [(0.0, 0.0, 0.0, 0.0, 0.0), (-0.25, 0.08, 0.001, -0.001, 0.0),
                                  (-0.4, 0.2, -0.003, 0.002, -0.05), (0.3, -0.1, 0.01, 0.02, 0.4)])
def test_normalised_to_pixel_matches_proto_camera(dist):
    rs = np.random.RandomState(0)
    K = np.array([[900.0, 0.7, 640.0], [0.0, 880.0, 360.0], [0.0, 0.0, 1.0]])
    dist = np.array(dist)
    xn = rs.uniform(-1.5, 1.5, (500, 2))
    expected = normalised_to_pixels(xn, K, dist)
    got = np.array([normalised_to_pixel(x, y, K, dist) for x, y in xn])
    assert np.abs(got - expected).max() <= 1e-9
