"""Rigid poses (SE(3)): conversions, relative poses, mirroring and moving poses across a stereo rig.

Conventions
-----------
* ``T_b_a`` maps points from frame ``a`` into frame ``b``: ``p_b = T_b_a @ p_a`` (jaxlie and the
  project-wide naming). Composition reads right to left: ``T_c_a = T_c_b @ T_b_a``.
* Camera frames are KITTI's: x right, y down, z forward; translations in metres, angles in radians.
* A pose is either a :class:`jaxlie.SE3` or a homogeneous matrix of shape ``(..., 4, 4)``. Every
  function here accepts both and returns the kind it received (``SE3`` in, ``SE3`` out; matrix in,
  matrix out), so batches of matrices broadcast over leading dims and SE3 batches work under
  ``jax.vmap``. Matrices are never re-orthonormalised.

KITTI odometry
--------------
Row ``i`` of ``poses/NN.txt`` is the 3x4 matrix ``T_world_cam0(i)``: it maps points from the left
grey camera (cam0) at frame ``i`` into the world frame, which is cam0 at frame 0. So

* ``relative_pose(T_world_a, T_world_b) = inv(T_world_a) @ T_world_b = T_a_b`` maps points from
  camera ``b`` into camera ``a``;
* to warp a source frame into a target frame (``warp.reproject``), the target's points must be
  moved into the source: ``T_src_tgt = relative_pose(T_world_src, T_world_tgt)``. Its inverse
  ``T_tgt_src = relative_pose(T_world_tgt, T_world_src)`` is the source camera's pose in the target
  frame; for a car driving forward from ``tgt = t`` to ``src = t + 1`` it has translation z > 0.

The colour cameras (cam2, cam3) are rectified to cam0: their projection matrices are
``P_k = K [I | t_k]`` with ``t_k`` the position of cam0 in camera ``k``'s frame. Use
:func:`rig_extrinsic_from_P` and :func:`relative_pose_in_rig_camera` to move cam0 poses to them.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np

Pose = jaxlie.SE3 | jax.Array

__all__ = [
    "Pose",
    "as_matrix",
    "as_se3",
    "axis_angle_to_rotation_matrix",
    "axis_angle_translation_to_matrix",
    "compose",
    "from_kitti_row",
    "from_matrix",
    "inverse",
    "mirror_pose",
    "relative_pose",
    "relative_pose_in_rig_camera",
    "rig_extrinsic_from_P",
    "rotation_and_translation",
    "to_kitti_row",
    "transform_points",
    "world_pose_in_rig_camera",
]

# Below this squared angle (rad^2) the Rodrigues coefficients use their Taylor series.
_SMALL_ANGLE2 = 1e-8


def _is_se3(T) -> bool:
    return isinstance(T, jaxlie.SE3)


def _homogeneous(R: jax.Array, t: jax.Array) -> jax.Array:
    """Stacks ``R (..., 3, 3)`` and ``t (..., 3)`` into ``(..., 4, 4)``."""
    top = jnp.concatenate([R, t[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(
        jnp.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), top.shape[:-2] + (1, 4)
    )
    return jnp.concatenate([top, bottom], axis=-2)


def as_matrix(T: Pose) -> jax.Array:
    """Returns the homogeneous matrix ``(..., 4, 4)`` of an ``SE3`` or a matrix (unchanged)."""
    if _is_se3(T):
        return T.as_matrix()
    T = jnp.asarray(T)
    chex.assert_axis_dimension(T, -1, 4)
    chex.assert_axis_dimension(T, -2, 4)
    return T


def from_matrix(T: jax.Array) -> jaxlie.SE3:
    """``(..., 4, 4)`` (or ``(..., 3, 4)``) homogeneous matrix -> :class:`jaxlie.SE3`.

    The rotation block is converted to a unit quaternion (jaxlie's ``SO3.from_matrix``); a slightly
    non-orthonormal block (KITTI's 7-digit text files) is projected onto the nearest rotation in the
    process.
    """
    T = jnp.asarray(T)
    if T.shape[-2:] not in ((4, 4), (3, 4)):
        raise ValueError(f"expected a (..., 4, 4) or (..., 3, 4) pose matrix, got shape {T.shape}")
    return jaxlie.SE3.from_rotation_and_translation(
        jaxlie.SO3.from_matrix(T[..., :3, :3]), T[..., :3, 3]
    )


def as_se3(T: Pose) -> jaxlie.SE3:
    """Returns ``T`` as a :class:`jaxlie.SE3` (converting a ``(..., 4, 4)`` matrix)."""
    return T if _is_se3(T) else from_matrix(T)


def _like(T_in: Pose, T_matrix: jax.Array) -> Pose:
    return from_matrix(T_matrix) if _is_se3(T_in) else T_matrix


def from_kitti_row(row: jax.Array) -> jax.Array:
    """KITTI pose / calibration row of 12 numbers (a row-major 3x4 matrix) -> ``(..., 4, 4)``.

    Args:
      row: ``(..., 12)``, e.g. one line of ``poses/NN.txt`` (``T_world_cam0``, metres).

    Returns:
      ``(..., 4, 4)`` homogeneous matrix with last row ``[0, 0, 0, 1]``.
    """
    row = jnp.asarray(row)
    chex.assert_axis_dimension(row, -1, 12)
    T34 = row.reshape(row.shape[:-1] + (3, 4))
    return _homogeneous(T34[..., :3], T34[..., 3])


def to_kitti_row(T: Pose) -> jax.Array:
    """Inverse of :func:`from_kitti_row`: pose -> ``(..., 12)`` row-major top 3x4 block."""
    T = as_matrix(T)
    return T[..., :3, :].reshape(T.shape[:-2] + (12,))


def rotation_and_translation(T: Pose) -> tuple[jax.Array, jax.Array]:
    """Splits a pose into ``R (..., 3, 3)`` and ``t (..., 3)`` (metres)."""
    if _is_se3(T):
        return T.rotation().as_matrix(), T.translation()
    T = as_matrix(T)
    return T[..., :3, :3], T[..., :3, 3]


def transform_points(T_b_a: Pose, points_a: jax.Array) -> jax.Array:
    """Maps points from frame ``a`` into frame ``b``: ``p_b = R p_a + t``.

    Args:
      T_b_a: a single pose (``SE3`` or ``(4, 4)``); batches of poses go through ``jax.vmap``.
      points_a: ``(..., 3)`` points in frame ``a`` (metres).

    Returns:
      ``(..., 3)`` points in frame ``b``.
    """
    chex.assert_axis_dimension(points_a, -1, 3)
    R, t = rotation_and_translation(T_b_a)
    chex.assert_shape(R, (3, 3))
    # Elementwise products instead of a matmul: exact float32 on every backend (no TF32).
    return jnp.sum(R * points_a[..., None, :], axis=-1) + t


def inverse(T_b_a: Pose) -> Pose:
    """``T_a_b = inv(T_b_a)`` using the rigid-transform structure (``R^T, -R^T t``)."""
    if _is_se3(T_b_a):
        return T_b_a.inverse()
    R, t = rotation_and_translation(T_b_a)
    Rt = jnp.swapaxes(R, -1, -2)
    return _homogeneous(Rt, -jnp.sum(Rt * t[..., None, :], axis=-1))


def compose(T_c_b: Pose, T_b_a: Pose) -> Pose:
    """``T_c_a = T_c_b @ T_b_a``. Both arguments must be of the same kind (SE3 or matrices)."""
    if _is_se3(T_c_b) != _is_se3(T_b_a):
        raise TypeError("compose: mix of jaxlie.SE3 and matrix poses; convert one with as_se3")
    if _is_se3(T_c_b):
        return T_c_b @ T_b_a
    return jnp.matmul(as_matrix(T_c_b), as_matrix(T_b_a), precision=jax.lax.Precision.HIGHEST)


def relative_pose(T_world_a: Pose, T_world_b: Pose) -> Pose:
    """Relative pose ``T_a_b = inv(T_world_a) @ T_world_b`` (maps points from ``b`` into ``a``).

    KITTI odometry rows are ``T_world_cam0``; for warping the source image into the target use
    ``T_src_tgt = relative_pose(T_world_src, T_world_tgt)`` (see the module docstring).

    Args:
      T_world_a: pose of camera ``a`` in the world, ``SE3`` or ``(..., 4, 4)``.
      T_world_b: pose of camera ``b`` in the world, same kind and broadcastable batch shape.

    Returns:
      ``T_a_b``, same kind as the inputs.
    """
    return compose(inverse(T_world_a), T_world_b)


def axis_angle_to_rotation_matrix(axis_angle: jax.Array) -> jax.Array:
    """Rodrigues' formula: axis-angle vector ``(..., 3)`` (radians) -> rotation ``(..., 3, 3)``.

    ``R = I + A(theta) [w]x + B(theta) [w]x^2`` with ``A = sin(theta)/theta``,
    ``B = (1 - cos(theta))/theta^2``. Near ``theta = 0`` both coefficients switch to their Taylor
    series behind a double ``where``, so values and gradients stay finite at exactly zero.
    """
    chex.assert_axis_dimension(axis_angle, -1, 3)
    w = axis_angle
    theta2 = jnp.sum(w * w, axis=-1)
    small = theta2 < _SMALL_ANGLE2
    theta2_safe = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(theta2_safe)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / theta2_safe)
    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    zero = jnp.zeros_like(wx)
    K = jnp.stack(
        [
            jnp.stack([zero, -wz, wy], axis=-1),
            jnp.stack([wz, zero, -wx], axis=-1),
            jnp.stack([-wy, wx, zero], axis=-1),
        ],
        axis=-2,
    )
    K2 = jnp.matmul(K, K, precision=jax.lax.Precision.HIGHEST)
    eye = jnp.eye(3, dtype=K.dtype)
    return eye + a[..., None, None] * K + b[..., None, None] * K2


def axis_angle_translation_to_matrix(axis_angle: jax.Array, translation: jax.Array) -> jax.Array:
    """Pose from an axis-angle rotation and a translation: ``[[R(axis_angle), t], [0, 1]]``.

    The translation is used as is (it is *not* the SE(3) tangent's ``rho``, which ``SE3.exp`` maps
    through the left Jacobian). This is the parameterisation pose networks predict.

    Args:
      axis_angle: ``(..., 3)`` rotation vector, radians.
      translation: ``(..., 3)`` metres, broadcastable against ``axis_angle``.

    Returns:
      ``(..., 4, 4)`` homogeneous matrix.
    """
    chex.assert_axis_dimension(translation, -1, 3)
    R = axis_angle_to_rotation_matrix(axis_angle)
    shape = jnp.broadcast_shapes(R.shape[:-2], translation.shape[:-1])
    R = jnp.broadcast_to(R, shape + (3, 3))
    t = jnp.broadcast_to(translation, shape + (3,)).astype(R.dtype)
    return _homogeneous(R, t)


# Conjugation by M = diag(-1, 1, 1): (M R M)_ij = m_i m_j R_ij and (M t)_i = m_i t_i.
_MIRROR_SIGNS = np.array([-1.0, 1.0, 1.0])


def mirror_pose(T_b_a: Pose) -> Pose:
    """The pose seen in horizontally mirrored images: ``M T M`` with ``M = diag(-1, 1, 1, 1)``.

    Mirroring an image about a vertical axis (``u -> W - 1 - u``, with ``cx -> W - 1 - cx``) is the
    camera-frame reflection ``x -> -x``. A point motion ``p_b = R p_a + t`` becomes
    ``M p_b = (M R M)(M p_a) + M t``; ``M R M`` is again a proper rotation (same angle, axis
    ``(a_x, -a_y, -a_z)``), so yaw and roll change sign, pitch and the forward motion stay, and the
    lateral translation changes sign. The map is an involution: ``mirror_pose(mirror_pose(T)) = T``.

    Args:
      T_b_a: ``SE3`` or ``(..., 4, 4)`` pose between two frames that are both mirrored.

    Returns:
      The mirrored pose, same kind as the input.
    """
    if _is_se3(T_b_a):
        # Conjugating by M = -Rx(pi) equals conjugating by Rx(pi): (w, x, y, z) -> (w, x, -y, -z).
        wxyz, t = T_b_a.rotation().wxyz, T_b_a.translation()
        q = wxyz * jnp.asarray([1.0, 1.0, -1.0, -1.0], dtype=wxyz.dtype)
        t = t * jnp.asarray(_MIRROR_SIGNS, dtype=t.dtype)
        return jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3(wxyz=q), t)
    R, t = rotation_and_translation(T_b_a)
    signs = jnp.asarray(_MIRROR_SIGNS, dtype=R.dtype)
    return _homogeneous(R * signs[:, None] * signs[None, :], t * signs)


def rig_extrinsic_from_P(P: jax.Array) -> jax.Array:
    """``T_cam_cam0`` of a rectified KITTI camera from its projection matrix ``P = K [I | t]``.

    KITTI's rectified cameras share cam0's orientation, so the rotation is the identity and
    ``t = K^-1 P[:, 3]`` is cam0's origin in this camera's frame (metres). For the odometry
    calibration, P2 gives ``t ~ (0.06, 0, 0)`` and P3 ``t ~ (-0.47, 0, 0)``: the stereo baseline
    between cam2 and cam3 is ``t2_x - t3_x ~ 0.53 m``.

    Args:
      P: ``(..., 3, 4)`` projection matrix in pixels.

    Returns:
      ``(..., 4, 4)`` ``T_cam_cam0`` (points in cam0 -> points in this camera).
    """
    P = jnp.asarray(P)
    chex.assert_axis_dimension(P, -1, 4)
    chex.assert_axis_dimension(P, -2, 3)
    t = jnp.linalg.solve(P[..., :3, :3], P[..., :3, 3:4])[..., 0]
    R = jnp.broadcast_to(jnp.eye(3, dtype=t.dtype), t.shape[:-1] + (3, 3))
    return _homogeneous(R, t)


def relative_pose_in_rig_camera(T_c0a_c0b: Pose, T_cam_cam0: Pose) -> Pose:
    """Moves a relative pose between two cam0 frames to another camera of the same rigid rig.

    ``T_ca_cb = T_cam_cam0 @ T_c0a_c0b @ inv(T_cam_cam0)``: points of camera ``k`` at time ``b``
    go to cam0 at ``b``, to cam0 at ``a``, then to camera ``k`` at ``a``.

    Args:
      T_c0a_c0b: relative pose of cam0 (``SE3`` or ``(..., 4, 4)``), e.g. from
        :func:`relative_pose` on KITTI odometry rows.
      T_cam_cam0: rig extrinsic, e.g. :func:`rig_extrinsic_from_P` ``(P2)``; same kind.

    Returns:
      ``T_ca_cb``, same kind as ``T_c0a_c0b``.
    """
    if _is_se3(T_c0a_c0b):
        T_cam_cam0 = as_se3(T_cam_cam0)
    else:
        T_cam_cam0 = as_matrix(T_cam_cam0)
    return compose(compose(T_cam_cam0, T_c0a_c0b), inverse(T_cam_cam0))


def world_pose_in_rig_camera(T_world_cam0: Pose, T_cam_cam0: Pose) -> Pose:
    """``T_world_cam = T_world_cam0 @ inv(T_cam_cam0)``: absolute pose of another rig camera."""
    if _is_se3(T_world_cam0):
        T_cam_cam0 = as_se3(T_cam_cam0)
    else:
        T_cam_cam0 = as_matrix(T_cam_cam0)
    return compose(T_world_cam0, inverse(T_cam_cam0))
