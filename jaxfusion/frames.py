"""Poses and frames, one copy: SE(2) mount composition, SE(3) transforms, rotations.

Conventions (ROS REP 103), used throughout jaxfusion:

* **Map frame**: metres, ``x``, ``y`` in the ground plane, ``z`` up; yaw counter-clockwise
  from ``+x`` (rad).
* **Robot and sensor (body) frames**: ``x`` forward, ``y`` left, ``z`` up.
* **Optical frame** (depth images): ``z`` forward, ``x`` right, ``y`` down;
  :data:`OPTICAL_FROM_BODY` takes body-frame vectors to it.
* **SE(2) pose**: ``(x, y, yaw)`` in metres and radians.  A sensor's mounting pose on the
  robot is an SE(2) pose in the robot frame; :func:`compose_mount` puts it in the map frame.
* **SE(3) pose**: a ``(4, 4)`` homogeneous transform taking points of a frame to its parent
  (camera to map, say), or ``(x, y, z, yaw, pitch[, roll])`` with
  ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``; positive pitch tilts ``x`` down, toward ``-z``.

Every function here is pure and un-jitted.  :func:`compose_mount` works on NumPy and on JAX
arrays (inside ``jit`` too); :func:`pose_matrix` and :func:`transform_points` compute in
float32 with ``jax.numpy``; :func:`rotation_matrix`, :func:`rotation_x`,
:func:`invert_transform`, :func:`quat_to_matrix` and :func:`yaw_pitch_roll` are host NumPy in
float64.  :func:`as_pose_matrix` checks its argument on the host (a ``ValueError`` naming it).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxfusion import _validate as V

#: optical (z forward, x right, y down) from body (x forward, y left, z up) axes:
#: ``p_optical = OPTICAL_FROM_BODY @ p_body``
OPTICAL_FROM_BODY = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


# ----------------------------------------------------------------------------------------------
# SE(2)


def compose_mount(robot, mount):
    """Map-frame SE(2) pose of a sensor mounted on the robot: ``robot ∘ mount``.

    ``x = rx + cos(ryaw) mx - sin(ryaw) my``, ``y = ry + sin(ryaw) mx + cos(ryaw) my``,
    ``yaw = ryaw + myaw`` (not wrapped).  NumPy in, NumPy out (the precision of the inputs);
    JAX in (or traced), ``jax.numpy`` out.

    Args:
        robot: ``(..., 3)`` robot pose ``(x, y, yaw)`` in the map frame (m, m, rad).
        mount: ``(..., 3)`` sensor pose ``(x, y, yaw)`` in the robot frame (m, m, rad);
            broadcast against ``robot``.

    Returns:
        ``(..., 3)`` sensor pose ``(x, y, yaw)`` in the map frame.
    """
    xp = jnp if isinstance(robot, jax.Array) or isinstance(mount, jax.Array) else np
    c, s = xp.cos(robot[..., 2]), xp.sin(robot[..., 2])
    x = robot[..., 0] + c * mount[..., 0] - s * mount[..., 1]
    y = robot[..., 1] + s * mount[..., 0] + c * mount[..., 1]
    return xp.stack(xp.broadcast_arrays(x, y, robot[..., 2] + mount[..., 2]), axis=-1)


# ----------------------------------------------------------------------------------------------
# SE(3)


def _rotation_rows(cy, sy, cp, sp, cr=None, sr=None, zero=0.0):
    """Rows of ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` from the angles' cosines and sines; without
    ``cr``, ``sr`` the roll factor is left out (``Rz(yaw) @ Ry(pitch)``, whose entries equal
    those with roll 0 up to the sign of a zero)."""
    if cr is None:
        return ((cy * cp, -sy, cy * sp),
                (sy * cp, cy, sy * sp),
                (-sp, zero, cp))
    return ((cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
            (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
            (-sp, cp * sr, cp * cr))


def rotation_matrix(yaw: float, pitch: float, roll: float | None = None) -> np.ndarray:
    """``(3, 3)`` float64 ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` on the host (angles in rad);
    ``roll=None`` leaves the roll factor out."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    if roll is None:
        return np.array(_rotation_rows(cy, sy, cp, sp))
    return np.array(_rotation_rows(cy, sy, cp, sp, math.cos(roll), math.sin(roll)))


def rotation_x(angle: float) -> np.ndarray:
    """``(3, 3)`` float64 rotation about ``x`` by ``angle`` (rad): ``Rx(angle)``."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def pose_matrix(x, y, z, yaw, pitch, roll=0.0) -> Float[Array, "4 4"]:
    """Homogeneous ``(4, 4)`` float32 transform of an SE(3) pose (child to parent frame).

    Args:
        x, y, z: position of the child frame in the parent frame (m).
        yaw, pitch, roll: radians; ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
    """
    f = jnp.float32
    cy, sy = jnp.cos(f(yaw)), jnp.sin(f(yaw))
    cp, sp = jnp.cos(f(pitch)), jnp.sin(f(pitch))
    cr, sr = jnp.cos(f(roll)), jnp.sin(f(roll))
    one, zero = jnp.ones((), jnp.float32), jnp.zeros((), jnp.float32)
    rot = _rotation_rows(cy, sy, cp, sp, cr, sr)
    rows = [list(rot[0]) + [f(x)], list(rot[1]) + [f(y)], list(rot[2]) + [f(z)], [zero, zero, zero, one]]
    return jnp.stack([jnp.stack([jnp.asarray(v, jnp.float32) for v in r]) for r in rows])


def as_pose_matrix(pose) -> Float[Array, "4 4"]:
    """Return ``pose`` as a ``(4, 4)`` float32 transform, checking it.

    Args:
        pose: ``(4, 4)`` transform, or ``(5,)`` ``(x, y, z, yaw, pitch)`` or ``(6,)``
            ``(x, y, z, yaw, pitch, roll)`` in metres and radians.

    Raises:
        ValueError: naming ``pose``, for another shape or a NaN / inf entry.
    """
    shp = tuple(np.shape(pose))
    if shp not in ((4, 4), (5,), (6,)):
        raise ValueError(f"pose must have shape (4, 4), (5,) or (6,), got {shp}")
    V.array("pose", pose, shape=shp, finite=True)
    p = jnp.asarray(pose, jnp.float32)
    if shp == (4, 4):
        return p
    if shp == (5,):
        # one compiled call on the host, where pose_matrix's ~30 eager operations cost ~4 ms (the
        # simulator and the replay call this once per camera frame); the same float32 values:
        # with roll 0 every product the compiler may fuse multiplies by an exact 1 or 0
        return _pose5(p)
    return pose_matrix(*[p[i] for i in range(shp[0])])


_pose5 = jax.jit(lambda p: pose_matrix(p[0], p[1], p[2], p[3], p[4]))


def transform_points(pose: Float[Array, "4 4"], points: Float[Array, "N 3"]) -> Float[Array, "N 3"]:
    """Apply a ``(4, 4)`` transform to ``(N, 3)`` points (m), elementwise (no dot), so that a
    NumPy reference doing the same float32 operations gets identical bits."""
    r = pose[:3, :3]
    px, py, pz = points[:, 0], points[:, 1], points[:, 2]
    out = [r[i, 0] * px + r[i, 1] * py + r[i, 2] * pz + pose[i, 3] for i in range(3)]
    return jnp.stack(out, axis=-1)


def invert_transform(t: np.ndarray) -> np.ndarray:
    """Inverse of a ``(4, 4)`` rigid transform (float64, host): ``[R^T, -R^T p]``."""
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def quat_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """``(3, 3)`` float64 rotation matrix of a quaternion ``x i + y j + z k + w``
    (normalised first).

    Raises:
        ValueError: for a zero or non-finite quaternion.
    """
    q = np.array([x, y, z, w], np.float64)
    n = float(np.linalg.norm(q))
    if not (math.isfinite(n) and n > 1e-12):
        raise ValueError(f"invalid quaternion {tuple(q)}")
    x, y, z, w = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def yaw_pitch_roll(r: np.ndarray) -> tuple[float, float, float]:
    """``(yaw, pitch, roll)`` (rad) with ``r = Rz(yaw) @ Ry(pitch) @ Rx(roll)``; at gimbal
    lock (``|pitch| = pi / 2``) roll is 0 and the rest goes into yaw."""
    pitch = -math.asin(max(-1.0, min(1.0, float(r[2, 0]))))
    yaw = math.atan2(float(r[1, 0]), float(r[0, 0]))
    roll = math.atan2(float(r[2, 1]), float(r[2, 2]))
    if abs(abs(r[2, 0]) - 1.0) < 1e-9:  # gimbal lock: put everything into yaw
        roll = 0.0
        yaw = math.atan2(-float(r[0, 1]), float(r[1, 1]))
    return yaw, pitch, roll


__all__ = ["OPTICAL_FROM_BODY", "compose_mount", "rotation_matrix", "rotation_x", "pose_matrix", "as_pose_matrix",
           "transform_points", "invert_transform", "quat_to_matrix", "yaw_pitch_roll"]
