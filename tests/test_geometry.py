import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from wildsplat.geometry import Sim3, look_at, qvec_to_rotmat, rotation_angle_deg, rotmat_to_qvec, umeyama


def test_quaternion_matches_scipy_hamilton_convention():
    rng = np.random.default_rng(0)
    for q_xyzw in Rotation.random(50, random_state=1).as_quat():
        q_wxyz = np.r_[q_xyzw[3], q_xyzw[:3]]
        ref = Rotation.from_quat(q_xyzw).as_matrix()
        np.testing.assert_allclose(qvec_to_rotmat(q_wxyz), ref, atol=1e-12)
        back = rotmat_to_qvec(ref)
        assert back[0] >= 0
        np.testing.assert_allclose(np.abs(back @ q_wxyz), 1.0, atol=1e-12)
    assert rng is not None


def test_rotation_angle():
    R = Rotation.from_rotvec([0, 0, np.radians(37.0)]).as_matrix()
    assert rotation_angle_deg(R) == pytest.approx(37.0)
    assert rotation_angle_deg(np.eye(3)) == 0.0


def test_umeyama_recovers_known_similarity():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(20, 3))
    R = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    truth = Sim3(2.5, R, np.array([1.0, -2.0, 0.5]))
    est = umeyama(src, truth.apply(src))
    assert est.scale == pytest.approx(2.5)
    np.testing.assert_allclose(est.R, R, atol=1e-12)
    np.testing.assert_allclose(est.t, truth.t, atol=1e-12)
    np.testing.assert_allclose(truth.inverse().apply(truth.apply(src)), src, atol=1e-12)


def test_look_at_is_an_opencv_camera():
    center, target = np.array([3.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0])
    R, t = look_at(center, target, up=np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    cam = R @ target + t
    assert cam[0] == pytest.approx(0) and cam[1] == pytest.approx(0) and cam[2] > 0
    above = R @ np.array([0.0, 0.0, 1.0]) + t
    assert above[1] < 0  # world up is image up, and image y points down
