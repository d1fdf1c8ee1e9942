"""tdcr.transforms: rigid inverses, quaternions both ways, Rodrigues, look_at."""

import numpy as np
import pytest

from tdcr import transforms as T


def _random_rotations(n, seed=0):
    rng = np.random.default_rng(seed)
    return [T.rotvec_to_matrix(rng.normal(0, 1.5, 3)) for _ in range(n)]


def test_quaternions_round_trip_for_every_branch_of_shepperds_method():
    # angles near pi exercise the branches where the trace is negative
    Rs = _random_rotations(200) + [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    for R in Rs:
        q = T.rotation_to_quaternion(R)
        assert abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(T.quaternion_to_rotation(*q), R, atol=1e-12)


def test_quaternion_agrees_with_scipy_and_a_zero_one_is_refused():
    from scipy.spatial.transform import Rotation

    for R in _random_rotations(20, seed=1):
        q = np.array(T.rotation_to_quaternion(R))
        ref = Rotation.from_matrix(R).as_quat()                # (x, y, z, w)
        assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-12
    with pytest.raises(ValueError, match="zero quaternion"):
        T.quaternion_to_rotation(0.0, 0.0, 0.0, 0.0)


def test_invert_and_transform_are_rigid_inverses():
    rng = np.random.default_rng(2)
    A = T.pose_matrix(_random_rotations(1, seed=3)[0], rng.normal(0, 0.3, 3))
    P = rng.normal(0, 0.1, (7, 3))
    np.testing.assert_allclose(T.transform(T.invert(A), T.transform(A, P)), P, atol=1e-14)
    np.testing.assert_allclose(T.invert(A) @ A, np.eye(4), atol=1e-14)
    assert T.transform(A, P[0]).shape == (3,)


def test_look_at_points_the_optical_axis_at_the_target():
    W = T.look_at([0.0, 0.3, 0.1], [0.0, 0.0, 0.05])
    z = W[:3, 2]
    d = np.array([0.0, -0.3, -0.05])
    np.testing.assert_allclose(z, d / np.linalg.norm(d), atol=1e-14)
    np.testing.assert_allclose(W[:3, :3].T @ W[:3, :3], np.eye(3), atol=1e-14)
    with pytest.raises(ValueError):
        T.look_at([0, 0, 0], [0, 0, 1])
