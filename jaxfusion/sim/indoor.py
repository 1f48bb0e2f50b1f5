"""An indoor simulator: walls, boxes and glass panes seen by a depth camera and an ultrasound array.

After Forouher et al., sections III-V: a robot carrying ASUS Xtion Pro Live depth cameras and
an array of Devantech SRF08 ultrasound sensors, driven by hand past transparent acrylic panes.
Host-side NumPy, vectorised over rays, beams and segments (the only Python loops run over time
steps: camera frames and the pose-noise filter), and seeded (:class:`numpy.random.Generator`
streams spawned from one seed, one per noise source, so that changing the camera does not change
the ultrasound noise).

World (2.5D)
    A set of named :class:`WorldObject` s: polylines or polygons in the map plane (m), extruded
    vertically over ``[z_min, z_max]`` (m).  The floor is not an object: rays that hit nothing
    but the floor return nothing (optionally the camera sees the floor at ``z = 0``).
    Materials: :data:`OPAQUE` (walls, boxes, pane stands: seen by both sensors) and
    :data:`TRANSPARENT` (glass, acrylic: the depth camera's infrared pattern passes through it;
    it reflects ultrasound).  Each object has a ``max_incidence`` (rad): an ultrasound ray that
    meets its surface at a larger angle of incidence (angle between the ray and the surface
    normal) is reflected away, specularly (section V: about 50 deg for the pane).  Objects with
    ``max_incidence = pi / 2`` reflect diffusely (an echo at any angle).  Box tops are not
    modelled: a camera ray entering a box from above meets the inside of its far side, which
    lies inside the box's footprint.

Ultrasound (Devantech SRF08)
    Each reading samples ``n_rays`` rays evenly across the horizontal opening angle ``fov``
    (30-40 deg); a ray ends at the first surface it meets (glass included) and gives an echo
    when that surface lies inside the vertical cone (same opening) and the angle of incidence
    is at most the surface's ``max_incidence``.  The reading is the first echo, the nearest
    valid one over the rays, plus Gaussian noise ``range_noise`` (m).  A ray past the incidence
    threshold is *lost* (``specular="lost"``) or, with ``specular="multipath"``, mirrored once
    at the surface and traced on; an echo from the second surface comes back along the same
    path with the *longer* range ``t1 + t2`` (one bounce only).  Readings follow the reading
    rules of :mod:`jaxfusion.core.beams`: ``+inf`` no echo (nothing within ``max_range``),
    ``-inf`` an echo closer than ``min_range``.  The sensors fire one at a time, round robin
    in mounting order, each at ``rate`` (about 8 Hz), so firings are ``1 / (rate * n)`` apart.

Depth camera (ASUS Xtion Pro Live)
    A pinhole camera of ``width x height`` pixels and ``hfov x vfov`` (58 x 45 deg), sampled
    at every ``stride``-th pixel (4 gives 160 x 120 rays).  Each ray ends at the first
    :data:`OPAQUE` surface within the object's height range; the depth (along the optical
    axis) is valid within ``[min_range, max_range]`` (0.8-3.5 m) and carries Gaussian noise
    of standard deviation ``noise * depth**2`` (m; 1.2e-3 /m gives 2.7 mm at 1.5 m and 1.5 cm
    at 3.5 m, the quadratic growth of structured-light disparity noise, Khoshelham and Elberink
    2012).  ``blinded`` (sunlight) gives frames with no valid point.  Frames come at ``rate``
    (30 Hz); only every ``frame_every``-th is simulated and logged (temporal down-sampling at
    the source, Fig. 6 step 1), keeping its 30 Hz frame number.

Robot
    Driven along waypoints: it turns on the spot at ``turn_rate`` (rad/s) to face the next
    waypoint, then drives straight at ``speed`` (m/s), and waits ``dwell`` (s) at the end.
    The *reported* poses (what a mapper receives, as from AMCL) are exact or carry a
    Gauss-Markov error (standard deviations ``pose_noise = (sigma_xy, sigma_yaw)``, time
    constant ``pose_noise_tau``); the sensors always sense from the true poses.

Frames and units: map frame x, y (m), yaw counter-clockwise from +x (rad); robot frame x
forward, y left; camera frame x forward, y left, z up (as :mod:`jaxfusion.frames`), camera
poses ``(x, y, z, yaw, pitch)`` with ``R = Rz(yaw) @ Ry(pitch)`` (positive pitch looks down);
times in seconds from the start of the run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jaxfusion import _validate as V
from jaxfusion.core.beams import Beams, make_beams
from jaxfusion.frames import compose_mount, rotation_matrix

OPAQUE = 0
TRANSPARENT = 1
MATERIAL_NAMES = ("opaque", "transparent")
SPECULAR_MODES = ("lost", "multipath")

#: default specular threshold of a glass or acrylic pane (section V)
PANE_MAX_INCIDENCE = math.radians(50.0)

_EPS = 1e-9


def _finite_array(name, value, shape):
    try:
        a = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a numeric array, got {value!r}") from None
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return a


def _non_negative(name, value):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a non-negative number, got {value!r}") from None
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return v


def _positive_int(name, value):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


def _angle(name, value, lo, hi, hi_inclusive=False):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an angle in rad, got {value!r}") from None
    ok = lo < v <= hi if hi_inclusive else lo < v < hi
    if not ok:
        br = "]" if hi_inclusive else ")"
        raise ValueError(f"{name} must lie in ({lo:.6g}, {hi:.6g}{br} rad, got {value!r}")
    return v


def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


# ----------------------------------------------------------------------------------------------
# world


@dataclass(frozen=True, eq=False)
class WorldObject:
    """One named object: a polyline or polygon in the map plane extruded over ``[z_min, z_max]``.

    Attributes:
        name: unique within a world (the metrics report per name).
        vertices: ``(K, 2)`` float64 map-frame vertices (m).
        closed: True when the last vertex joins the first (a ring).
        filled: True for a solid footprint (a box); False for a thin surface (wall, pane).
        material: :data:`OPAQUE` or :data:`TRANSPARENT`.
        z_min, z_max: vertical extent (m), ``z_min < z_max``.
        max_incidence: specular threshold for ultrasound (rad) in ``(0, pi/2]``.
    """

    name: str
    vertices: np.ndarray
    closed: bool
    filled: bool
    material: int
    z_min: float
    z_max: float
    max_incidence: float

    @property
    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """``(a, b)``: ``(E, 2)`` start and end points of the object's edges (m)."""
        v = self.vertices
        if self.closed:
            return v, np.roll(v, -1, axis=0)
        return v[:-1], v[1:]


def make_object(name: str, vertices, *, closed: bool = False, filled: bool = False,
                material: int = OPAQUE, z_min: float = 0.0, z_max: float = 2.0,
                max_incidence: float | None = None) -> WorldObject:
    """Build a :class:`WorldObject`, checking its arguments.

    Args:
        name: non-empty name.
        vertices: ``(K, 2)`` map-frame vertices (m); ``K >= 2``, ``K >= 3`` when closed.
        closed, filled: see :class:`WorldObject` (``filled`` requires ``closed``).
        material: :data:`OPAQUE` or :data:`TRANSPARENT`.
        z_min, z_max: vertical extent (m).
        max_incidence: specular threshold (rad); default :data:`PANE_MAX_INCIDENCE` for
            transparent objects and ``pi / 2`` (diffuse) for opaque ones.

    Raises:
        ValueError: naming the argument, for an empty name, bad vertices, an unknown material,
            ``z_min >= z_max``, or ``max_incidence`` outside ``(0, pi/2]``.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a non-empty string, got {name!r}")
    v = _finite_array("vertices", vertices, (None, 2))
    if v.shape[0] < (3 if closed else 2):
        raise ValueError(f"vertices must hold at least {3 if closed else 2} points, got {v.shape[0]}")
    if filled and not closed:
        raise ValueError("filled requires closed=True")
    if material not in (OPAQUE, TRANSPARENT):
        raise ValueError(f"material must be OPAQUE (0) or TRANSPARENT (1), got {material!r}")
    lo, hi = float(z_min), float(z_max)
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo >= hi:
        raise ValueError(f"z_min must be < z_max (finite), got z_min={z_min!r}, z_max={z_max!r}")
    if max_incidence is None:
        max_incidence = PANE_MAX_INCIDENCE if material == TRANSPARENT else math.pi / 2
    mi = _angle("max_incidence", max_incidence, 0.0, math.pi / 2, hi_inclusive=True)
    return WorldObject(name=name, vertices=v, closed=bool(closed), filled=bool(filled),
                       material=int(material), z_min=lo, z_max=hi, max_incidence=mi)


def wall(name: str, vertices, *, height: float = 2.0, closed: bool = False,
         max_incidence: float | None = None) -> WorldObject:
    """An opaque wall (a polyline of zero thickness) from the floor to ``height`` (m)."""
    return make_object(name, vertices, closed=closed, material=OPAQUE, z_min=0.0,
                       z_max=V.positive("height", height), max_incidence=max_incidence)


def pane(name: str, a, b, *, z_min: float = 0.0, z_max: float = 1.0,
         max_incidence: float = PANE_MAX_INCIDENCE) -> WorldObject:
    """A transparent pane (glass, acrylic) from ``a`` to ``b`` (m), of zero thickness."""
    pts = np.stack([_finite_array("a", a, (2,)), _finite_array("b", b, (2,))])
    return make_object(name, pts, material=TRANSPARENT, z_min=z_min, z_max=z_max,
                       max_incidence=max_incidence)


def box(name: str, centre, size, *, yaw: float = 0.0, z_min: float = 0.0, z_max: float = 0.5,
        material: int = OPAQUE, max_incidence: float | None = None) -> WorldObject:
    """A solid rectangular box: ``centre`` (m), ``size = (length, width)`` (m) along its own x
    and y axes, rotated by ``yaw`` (rad)."""
    c = _finite_array("centre", centre, (2,))
    s = _finite_array("size", size, (2,))
    if np.any(s <= 0):
        raise ValueError(f"size must be > 0, got {tuple(s)}")
    half = 0.5 * s
    corners = np.array([[-half[0], -half[1]], [half[0], -half[1]], [half[0], half[1]],
                        [-half[0], half[1]]])
    cy, sy = math.cos(yaw), math.sin(yaw)
    rot = np.array([[cy, -sy], [sy, cy]])
    return make_object(name, c + corners @ rot.T, closed=True, filled=True, material=material,
                       z_min=z_min, z_max=z_max, max_incidence=max_incidence)


@dataclass(frozen=True, eq=False)
class World:
    """Named objects and their edges packed into arrays for vectorised ray casting.

    Attributes:
        objects: the :class:`WorldObject` s.
        seg_a, seg_b: ``(S, 2)`` edge end points (m).
        seg_object: ``(S,)`` int, index into ``objects``.
        seg_z_min, seg_z_max: ``(S,)`` vertical extent (m).
        seg_transparent: ``(S,)`` bool.
        seg_cos_max: ``(S,)`` cosine of the specular threshold ``max_incidence``.
    """

    objects: tuple
    seg_a: np.ndarray
    seg_b: np.ndarray
    seg_object: np.ndarray
    seg_z_min: np.ndarray
    seg_z_max: np.ndarray
    seg_transparent: np.ndarray
    seg_cos_max: np.ndarray

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.objects)

    def index(self, name: str) -> int:
        """Index of the object called ``name``; ``ValueError`` if there is none."""
        names = self.names
        if name not in names:
            raise ValueError(f"no object named {name!r}; objects are {names}")
        return names.index(name)

    def __getitem__(self, name: str) -> WorldObject:
        return self.objects[self.index(name)]

    def bounds(self) -> tuple[float, float, float, float]:
        """``(x_min, y_min, x_max, y_max)`` of all vertices (m)."""
        v = np.concatenate([o.vertices for o in self.objects])
        return (float(v[:, 0].min()), float(v[:, 1].min()), float(v[:, 0].max()),
                float(v[:, 1].max()))


def make_world(objects) -> World:
    """Pack :class:`WorldObject` s into a :class:`World`.

    Raises:
        ValueError: for an empty list, an item that is not a :class:`WorldObject`, or two
            objects with the same name.
    """
    objs = tuple(objects)
    if not objs:
        raise ValueError("objects must hold at least one WorldObject")
    for o in objs:
        if not isinstance(o, WorldObject):
            raise ValueError(f"objects must be WorldObject instances, got {type(o).__name__}")
    names = [o.name for o in objs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"object names must be unique, repeated: {dup}")
    a, b, idx = [], [], []
    for i, o in enumerate(objs):
        ea, eb = o.edges
        a.append(ea)
        b.append(eb)
        idx.append(np.full(len(ea), i, np.int32))
    seg_object = np.concatenate(idx)

    def per_seg(f):
        return np.asarray([f(objs[i]) for i in seg_object])

    return World(objects=objs, seg_a=np.concatenate(a), seg_b=np.concatenate(b),
                 seg_object=seg_object, seg_z_min=per_seg(lambda o: o.z_min),
                 seg_z_max=per_seg(lambda o: o.z_max),
                 seg_transparent=per_seg(lambda o: o.material == TRANSPARENT).astype(bool),
                 seg_cos_max=per_seg(lambda o: math.cos(o.max_incidence)))


# ----------------------------------------------------------------------------------------------
# ray casting (vectorised over rays x segments)


def _ray_segment_t(o, d, a, b):
    """Ray parameters of the crossings of rays ``o + t d`` with segments ``[a, b]`` (2D).

    Args:
        o, d: ``(R, 2)`` ray origins and directions (any length; ``t`` is in units of ``d``).
        a, b: ``(S, 2)`` segment end points.

    Returns:
        ``(R, S)`` float64 ``t > 0`` of each crossing, ``+inf`` where the ray misses (parallel
        rays miss).
    """
    e = b - a  # (S, 2)
    denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # cross(d, e)
    wx = a[None, :, 0] - o[:, None, 0]
    wy = a[None, :, 1] - o[:, None, 1]
    ok = np.abs(denom) > _EPS
    safe = np.where(ok, denom, 1.0)
    t = (wx * e[None, :, 1] - wy * e[None, :, 0]) / safe  # cross(w, e) / cross(d, e)
    s = (wx * d[:, None, 1] - wy * d[:, None, 0]) / safe  # cross(w, d) / cross(d, e)
    hit = ok & (t > 1e-7) & (s >= 0.0) & (s <= 1.0)
    return np.where(hit, t, np.inf)


def _seg_normals(world: World):
    e = world.seg_b - world.seg_a
    n = np.stack([-e[:, 1], e[:, 0]], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def cast_rays(world: World, origins, directions, *, z0=None, dz=None, tan_half_v=None,
              include_transparent: bool = True):
    """First surface met by each ray (2D, or 3D against the extruded objects).

    Args:
        world: the :class:`World`.
        origins: ``(R, 2)`` ray origins in the map plane (m).
        directions: ``(R, 2)`` horizontal ray directions; ``t`` is in units of their length.
        z0, dz: optional ``(R,)`` height of the origin (m) and rise per unit ``t``: a 3D ray
            ``z = z0 + t dz`` meets an edge only within the object's ``[z_min, z_max]``.
        tan_half_v: optional scalar, with ``z0``: a vertical *cone* of half-opening
            ``atan(tan_half_v)`` around ``z0`` (``dz`` ignored) meets an edge when its height
            range overlaps ``[z0 - t tan_half_v, z0 + t tan_half_v]`` (``t`` in metres).
        include_transparent: False to let rays pass through :data:`TRANSPARENT` objects.

    Returns:
        ``(t, seg)``: ``(R,)`` float64 parameter of the first surface (``+inf`` for none) and
        ``(R,)`` int segment index into the world's packed edges (-1 for none).
    """
    o = np.asarray(origins, np.float64)
    d = np.asarray(directions, np.float64)
    t = _ray_segment_t(o, d, world.seg_a, world.seg_b)
    if not include_transparent:
        t = np.where(world.seg_transparent[None, :], np.inf, t)
    if z0 is not None:
        z0 = np.asarray(z0, np.float64)[:, None]
        tt = np.where(np.isfinite(t), t, 0.0)
        if tan_half_v is not None:
            lo, hi = z0 - tt * tan_half_v, z0 + tt * tan_half_v
        else:
            lo = hi = z0 + tt * np.asarray(dz, np.float64)[:, None]
        inside = (hi >= world.seg_z_min[None, :]) & (lo <= world.seg_z_max[None, :])
        t = np.where(inside, t, np.inf)
    seg = np.argmin(t, axis=1)
    tmin = t[np.arange(t.shape[0]), seg]
    return tmin, np.where(np.isfinite(tmin), seg, -1)


# ----------------------------------------------------------------------------------------------
# ultrasound array


#: default mounting of the ultrasound array (Fig. 5: mostly to the front-left): seven sensors
#: on an arc of radius 0.25 m around the robot centre, facing -15 ... 75 deg in 15 deg steps;
#: rows ``(x, y, yaw)`` in the robot frame (m, m, rad)
DEFAULT_US_YAWS = np.radians([-15.0, 0.0, 15.0, 30.0, 45.0, 60.0, 75.0])
DEFAULT_US_MOUNTS = np.stack([0.25 * np.cos(DEFAULT_US_YAWS), 0.25 * np.sin(DEFAULT_US_YAWS),
                              DEFAULT_US_YAWS], axis=-1)


@dataclass(frozen=True, eq=False)
class UltrasoundArray:
    """An array of SRF08-like ultrasound sensors (see the module docs).

    Attributes:
        mounts: ``(n, 3)`` sensor poses ``(x, y, yaw)`` in the robot frame (m, m, rad); the
            firing order.
        z: mounting height (m).
        fov: full opening angle (rad), horizontal and vertical.
        min_range, max_range: readings below are ``-inf``, beyond (or no echo) ``+inf`` (m).
        rate: readings per second per sensor (Hz).
        range_noise: standard deviation of the Gaussian range noise (m).
        n_rays: rays sampled across the opening angle.
        specular: ``"lost"`` or ``"multipath"``.
    """

    mounts: np.ndarray
    z: float
    fov: float
    min_range: float
    max_range: float
    rate: float
    range_noise: float
    n_rays: int
    specular: str

    @property
    def n(self) -> int:
        return int(self.mounts.shape[0])


def ultrasound_array(mounts=None, *, z: float = 0.3, fov: float = math.radians(35.0),
                     min_range: float = 0.03, max_range: float = 3.0, rate: float = 8.0,
                     range_noise: float = 0.02, n_rays: int = 15,
                     specular: str = "lost") -> UltrasoundArray:
    """Build an :class:`UltrasoundArray`, checking its arguments.

    Args:
        mounts: ``(n, 3)`` robot-frame ``(x, y, yaw)`` (m, m, rad); default
            :data:`DEFAULT_US_MOUNTS`.
        z, fov, min_range, max_range, rate, range_noise, n_rays, specular: see
            :class:`UltrasoundArray`.

    Raises:
        ValueError: naming the argument, for bad mounts, ``fov`` outside ``(0, pi)``,
            ``max_range <= min_range``, a non-positive rate or ray count, negative noise, or an
            unknown specular mode.
    """
    m = DEFAULT_US_MOUNTS if mounts is None else mounts
    m = _finite_array("mounts", m, (None, 3))
    if m.shape[0] == 0:
        raise ValueError("mounts must hold at least one sensor")
    f = _angle("fov", fov, 0.0, math.pi)
    lo = _non_negative("min_range", min_range)
    hi = V.positive("max_range", max_range)
    if hi <= lo:
        raise ValueError(f"max_range must be > min_range, got {max_range!r} <= {min_range!r}")
    if specular not in SPECULAR_MODES:
        raise ValueError(f"specular must be one of {SPECULAR_MODES}, got {specular!r}")
    try:
        zz = float(z)
    except (TypeError, ValueError):
        raise ValueError(f"z must be a finite number, got {z!r}") from None
    if not math.isfinite(zz):
        raise ValueError(f"z must be finite, got {z!r}")
    return UltrasoundArray(mounts=m, z=zz, fov=f, min_range=lo, max_range=hi,
                           rate=V.positive("rate", rate),
                           range_noise=_non_negative("range_noise", range_noise),
                           n_rays=_positive_int("n_rays", n_rays), specular=specular)


def sensor_poses(robot_poses, mounts):
    """Map-frame poses of sensors mounted on the robot.

    Args:
        robot_poses: ``(K, 3)`` robot ``(x, y, yaw)`` in the map frame (m, m, rad).
        mounts: ``(K, 3)`` (or ``(3,)``) sensor ``(x, y, yaw)`` in the robot frame.

    Returns:
        ``(K, 3)`` float64 sensor ``(x, y, yaw)`` in the map frame, yaw wrapped to ``[-pi, pi)``.
    """
    p = np.asarray(robot_poses, np.float64)
    m = np.broadcast_to(np.asarray(mounts, np.float64), p.shape)
    out = compose_mount(p, m)
    out[:, 2] = _wrap(out[:, 2])
    return out


def ultrasound_ranges(world: World, us: UltrasoundArray, poses, rng=None):
    """Simulate one reading per sensor pose (see the module docs for the echo model).

    Args:
        world: the :class:`World`.
        us: the :class:`UltrasoundArray` (opening angle, ranges, noise, rays, specular mode).
        poses: ``(K, 3)`` true sensor poses ``(x, y, yaw)`` in the map frame (m, m, rad).
        rng: :class:`numpy.random.Generator` for the range noise; None for no noise.

    Returns:
        ``(range, true_range, obj)``: ``(K,)`` float32 readings (m; ``+inf`` no echo,
        ``-inf`` too close), ``(K,)`` float64 noise-free first-echo range (``+inf`` for none,
        not clipped to the sensor's interval), and ``(K,)`` int32 index of the object that
        gave the reported echo (for a multipath echo, the second surface; -1 when the
        reading is ``+inf``).
    """
    p = np.asarray(poses, np.float64).reshape(-1, 3)
    k, nr = p.shape[0], us.n_rays
    offs = np.linspace(-0.5 * us.fov, 0.5 * us.fov, nr) if nr > 1 else np.zeros(1)
    ang = (p[:, 2:3] + offs[None, :]).reshape(-1)
    d = np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    o = np.repeat(p[:, :2], nr, axis=0)
    z0 = np.full(o.shape[0], us.z)
    tanv = math.tan(0.5 * us.fov)
    t, seg = cast_rays(world, o, d, z0=z0, tan_half_v=tanv)
    normals = _seg_normals(world)
    hit = seg >= 0
    sg = np.where(hit, seg, 0)
    cos_inc = np.abs(np.sum(d * normals[sg], axis=-1))
    ok = hit & (cos_inc >= world.seg_cos_max[sg] - 1e-12)
    rng_ray = np.where(ok, t, np.inf)
    obj_ray = np.where(ok, world.seg_object[sg], -1)
    if us.specular == "multipath":
        lost = hit & ~ok
        if np.any(lost):
            li = np.nonzero(lost)[0]
            n = normals[sg[li]]
            d1 = d[li]
            d2 = d1 - 2.0 * np.sum(d1 * n, axis=-1, keepdims=True) * n
            p1 = o[li] + t[li, None] * d1
            # the second leg's vertical cone continues from the first: lift the origin by the
            # cone growth over t1 via a conservative height window (same centre height)
            t2, seg2 = cast_rays(world, p1 + 1e-6 * d2, d2, z0=z0[li], tan_half_v=tanv)
            hit2 = (seg2 >= 0) & (seg2 != sg[li])
            s2 = np.where(hit2, seg2, 0)
            cos2 = np.abs(np.sum(d2 * normals[s2], axis=-1))
            ok2 = hit2 & (cos2 >= world.seg_cos_max[s2] - 1e-12)
            rng_ray[li] = np.where(ok2, t[li] + t2 + 1e-6, np.inf)
            obj_ray[li] = np.where(ok2, world.seg_object[s2], -1)
    rng_ray = rng_ray.reshape(k, nr)
    obj_ray = obj_ray.reshape(k, nr)
    first = np.argmin(rng_ray, axis=1)
    true_r = rng_ray[np.arange(k), first]
    obj = np.where(np.isfinite(true_r), obj_ray[np.arange(k), first], -1).astype(np.int32)
    noise = np.zeros(k) if rng is None or us.range_noise == 0 else rng.normal(0.0, us.range_noise, k)
    meas = np.where(np.isfinite(true_r), true_r + noise, np.inf)
    meas = np.where(meas > us.max_range, np.inf, meas)
    meas = np.where(meas < us.min_range, -np.inf, meas)
    obj = np.where(np.isposinf(meas), -1, obj).astype(np.int32)
    return meas.astype(np.float32), true_r, obj


# ----------------------------------------------------------------------------------------------
# depth camera


#: default depth cameras: three on a 0.2 m arc at 0.6 m, facing -5, 30 and 65 deg, so that
#: their views hold the ultrasound cones (-32.5 ... 92.5 deg), as section III and Fig. 5 of
#: Forouher et al. state of their robot, from 0.8-0.85 m out from each sensor to its 3 m
#: reach (:func:`cone_coverage`).  Nearer than that no camera sees (the Xtion's 0.8 m minimum
#: depth): an echo there meets the gate with only what the cameras saw of those cells from
#: further away.  Rows ``(x, y, z, yaw, pitch)`` in the robot frame (m, m, m, rad, rad)
DEFAULT_CAMERA_YAWS = np.radians([-5.0, 30.0, 65.0])
DEFAULT_CAMERA_MOUNTS = np.stack([0.2 * np.cos(DEFAULT_CAMERA_YAWS), 0.2 * np.sin(DEFAULT_CAMERA_YAWS),
                                  np.full(3, 0.6), DEFAULT_CAMERA_YAWS, np.zeros(3)], axis=-1)


@dataclass(frozen=True, eq=False)
class DepthCamera:
    """Structured-light depth cameras like the ASUS Xtion Pro Live (see the module docs).

    Attributes:
        mounts: ``(m, 5)`` camera poses ``(x, y, z, yaw, pitch)`` in the robot frame.
        hfov, vfov: full fields of view (rad).
        width, height: image size (pixels).
        stride: every ``stride``-th pixel is simulated, in both directions.
        min_range, max_range: valid depth interval (m, along the optical axis).
        noise: depth noise coefficient (1/m): standard deviation ``noise * depth**2`` (m).
        rate: frame rate (Hz).
        frame_every: simulate and log every ``frame_every``-th frame.
        blinded: True for no returns at all (sunlight).
        see_floor: True to return points on the floor plane ``z = 0``.
    """

    mounts: np.ndarray
    hfov: float
    vfov: float
    width: int
    height: int
    stride: int
    min_range: float
    max_range: float
    noise: float
    rate: float
    frame_every: int
    blinded: bool
    see_floor: bool

    @property
    def n_points(self) -> int:
        """Points per frame: ``ceil(width / stride) * ceil(height / stride)``."""
        return (-(-self.width // self.stride)) * (-(-self.height // self.stride))

    def rays(self) -> np.ndarray:
        """``(N, 3)`` float64 ray directions in the camera frame (x forward, y left, z up),
        scaled so that ``x = 1`` (a point at depth ``r`` is ``r * ray``), row-major over the
        sampled pixels from the top-left."""
        fx = 0.5 * self.width / math.tan(0.5 * self.hfov)
        fy = 0.5 * self.height / math.tan(0.5 * self.vfov)
        u = np.arange(0, self.width, self.stride) + 0.5 * self.stride
        v = np.arange(0, self.height, self.stride) + 0.5 * self.stride
        uu, vv = np.meshgrid(u, v)
        left = -(uu.reshape(-1) - 0.5 * self.width) / fx
        up = -(vv.reshape(-1) - 0.5 * self.height) / fy
        return np.stack([np.ones_like(left), left, up], axis=-1)


def depth_camera(mounts=None, *, hfov: float = math.radians(58.0), vfov: float = math.radians(45.0),
                 width: int = 640, height: int = 480, stride: int = 4, min_range: float = 0.8,
                 max_range: float = 3.5, noise: float = 1.2e-3, rate: float = 30.0,
                 frame_every: int = 6, blinded: bool = False,
                 see_floor: bool = False) -> DepthCamera:
    """Build a :class:`DepthCamera`, checking its arguments.

    Raises:
        ValueError: naming the argument, for bad mounts, a field of view outside ``(0, pi)``,
            a non-positive size, stride, rate or ``frame_every``, ``max_range <= min_range``
            or negative noise.
    """
    m = DEFAULT_CAMERA_MOUNTS if mounts is None else mounts
    m = _finite_array("mounts", m, (None, 5))
    if m.shape[0] == 0:
        raise ValueError("mounts must hold at least one camera")
    lo = _non_negative("min_range", min_range)
    hi = V.positive("max_range", max_range)
    if hi <= lo:
        raise ValueError(f"max_range must be > min_range, got {max_range!r} <= {min_range!r}")
    return DepthCamera(mounts=m, hfov=_angle("hfov", hfov, 0.0, math.pi),
                       vfov=_angle("vfov", vfov, 0.0, math.pi),
                       width=_positive_int("width", width), height=_positive_int("height", height),
                       stride=_positive_int("stride", stride), min_range=lo, max_range=hi,
                       noise=_non_negative("noise", noise), rate=V.positive("rate", rate),
                       frame_every=_positive_int("frame_every", frame_every),
                       blinded=bool(blinded), see_floor=bool(see_floor))


def cone_coverage(ultrasound: UltrasoundArray, camera: DepthCamera, *, n_range: int = 281,
                  n_bearing: int = 71) -> np.ndarray:
    """How far out each ultrasound cone lies inside the cameras' views, in plan view (host).

    A point of a cone (sensor ``s``, range ``r`` from the sensor, bearing within ``fov / 2``
    of its axis) is covered when some camera sees it: its bearing from that camera is within
    ``hfov / 2`` of the camera's axis and its depth along that axis within ``[min_range,
    max_range]``.  Heights are not checked (the world is 2.5D: an object that stands on the
    floor is seen by a camera whose view meets any part of its height).

    Args:
        ultrasound, camera: the rig (robot-frame mounts).
        n_range, n_bearing: samples along ``[0, ultrasound.max_range]`` and across the cone.

    Returns:
        ``(n,)`` float64: for each sensor the nearest range (m from the sensor) from which its
        cone, out to ``max_range``, is covered at every sampled bearing; ``inf`` where even
        the cone's far end is not.
    """
    r = np.linspace(0.0, ultrasound.max_range, n_range)
    b = np.linspace(-0.5 * ultrasound.fov, 0.5 * ultrasound.fov, n_bearing)
    out = np.full(ultrasound.n, np.inf)
    for i, (sx, sy, syaw) in enumerate(ultrasound.mounts):
        ang = syaw + b[None, :]
        px = sx + r[:, None] * np.cos(ang)
        py = sy + r[:, None] * np.sin(ang)
        seen = np.zeros(px.shape, bool)
        for cx, cy, _, cyaw, _ in camera.mounts:
            dx, dy = px - cx, py - cy
            depth = dx * np.cos(cyaw) + dy * np.sin(cyaw)
            lateral = -dx * np.sin(cyaw) + dy * np.cos(cyaw)
            inside = (depth > 0) & (np.abs(np.arctan2(lateral, depth)) <= 0.5 * camera.hfov)
            seen |= inside & (depth >= camera.min_range) & (depth <= camera.max_range)
        row_ok = seen.all(axis=1)
        bad = np.nonzero(~row_ok)[0]
        if len(bad) == 0:
            out[i] = 0.0
        elif bad[-1] < len(r) - 1:
            out[i] = r[bad[-1] + 1]
    return out


def camera_poses(robot_poses, mount):
    """Map-frame camera poses ``(x, y, z, yaw, pitch)`` for a ``(5,)`` robot-frame mount and
    ``(K, 3)`` robot poses; returns ``(K, 5)`` float64."""
    m = np.asarray(mount, np.float64)
    xy = sensor_poses(robot_poses, np.array([m[0], m[1], m[3]]))
    k = xy.shape[0]
    return np.concatenate([xy[:, :2], np.full((k, 1), m[2]), xy[:, 2:3], np.full((k, 1), m[4])],
                          axis=-1)


def render_frame(world: World, cam: DepthCamera, pose, rng=None):
    """One depth frame as a point cloud in the camera frame.

    Args:
        world: the :class:`World`.
        cam: the :class:`DepthCamera`.
        pose: ``(5,)`` true camera pose ``(x, y, z, yaw, pitch)`` in the map frame.
        rng: :class:`numpy.random.Generator` for the depth noise; None for none.

    Returns:
        ``(points, mask)``: ``(N, 3)`` float32 points (m; x forward, y left, z up), zero where
        invalid, and ``(N,)`` bool, True for a return.  Transparent objects are invisible;
        depths outside ``[min_range, max_range]`` and a blinded camera give no return.
    """
    rays = cam.rays()
    n = rays.shape[0]
    if cam.blinded:
        return np.zeros((n, 3), np.float32), np.zeros(n, bool)
    x, y, z, yaw, pitch = (float(v) for v in pose)
    dm = rays @ rotation_matrix(yaw, pitch).T  # map-frame directions per unit depth
    o = np.broadcast_to(np.array([x, y]), (n, 2))
    t, _ = cast_rays(world, o, dm[:, :2], z0=np.full(n, z), dz=dm[:, 2], include_transparent=False)
    if cam.see_floor:
        down = dm[:, 2] < -_EPS
        t_floor = np.where(down, -z / np.where(down, dm[:, 2], -1.0), np.inf)
        t = np.minimum(t, t_floor)
    valid = np.isfinite(t) & (t >= cam.min_range) & (t <= cam.max_range)
    depth = np.where(valid, t, 0.0)
    if rng is not None and cam.noise > 0:
        depth = depth + np.where(valid, rng.normal(0.0, 1.0, n) * cam.noise * depth * depth, 0.0)
    pts = rays * depth[:, None]
    return pts.astype(np.float32), valid


# ----------------------------------------------------------------------------------------------
# robot route


@dataclass(frozen=True, eq=False)
class Route:
    """Waypoints driven as turn-on-the-spot then straight legs (see the module docs).

    Attributes:
        waypoints: ``(M, 2)`` map-frame points (m), ``M >= 2``.
        speed: driving speed (m/s).
        turn_rate: turning rate on the spot (rad/s).
        dwell: time waiting at the last waypoint (s).
        start_yaw: initial heading (rad); the first leg's heading when None.
    """

    waypoints: np.ndarray
    speed: float
    turn_rate: float
    dwell: float
    start_yaw: float | None

    def _phases(self):
        w = self.waypoints
        legs = np.diff(w, axis=0)
        heading = np.arctan2(legs[:, 1], legs[:, 0])
        yaw = heading[0] if self.start_yaw is None else float(self.start_yaw)
        t0, dur, p0, p1, y0, y1 = [], [], [], [], [], []
        t = 0.0
        for i in range(len(legs)):  # a handful of legs
            dyaw = float(_wrap(heading[i] - yaw))
            for (dt, a, b, ya, yb) in ((abs(dyaw) / self.turn_rate, w[i], w[i], yaw, yaw + dyaw),
                                       (float(np.hypot(*legs[i])) / self.speed, w[i], w[i + 1],
                                        yaw + dyaw, yaw + dyaw)):
                t0.append(t), dur.append(dt), p0.append(a), p1.append(b), y0.append(ya), y1.append(yb)
                t += dt
            yaw = yaw + dyaw
        t0.append(t), dur.append(self.dwell), p0.append(w[-1]), p1.append(w[-1])
        y0.append(yaw), y1.append(yaw)
        return (np.asarray(t0), np.asarray(dur), np.asarray(p0), np.asarray(p1), np.asarray(y0),
                np.asarray(y1))

    @property
    def duration(self) -> float:
        """Time to drive the whole route and dwell (s)."""
        t0, dur, *_ = self._phases()
        return float(t0[-1] + dur[-1])

    def pose_at(self, t) -> np.ndarray:
        """``(K, 3)`` float64 true robot poses ``(x, y, yaw)`` at times ``t`` (s); times past
        the end hold the final pose."""
        tt = np.atleast_1d(np.asarray(t, np.float64))
        t0, dur, p0, p1, y0, y1 = self._phases()
        k = np.clip(np.searchsorted(t0, tt, side="right") - 1, 0, len(t0) - 1)
        f = np.clip((tt - t0[k]) / np.where(dur[k] > 0, dur[k], 1.0), 0.0, 1.0)
        f = np.where(dur[k] > 0, f, 1.0)
        xy = p0[k] + f[:, None] * (p1[k] - p0[k])
        return np.concatenate([xy, _wrap(y0[k] + f * (y1[k] - y0[k]))[:, None]], axis=-1)


def make_route(waypoints, *, speed: float = 0.3, turn_rate: float = 0.6, dwell: float = 0.0,
               start_yaw: float | None = None) -> Route:
    """Build a :class:`Route` (default 0.3 m/s, a slow walk, and 0.6 rad/s on the spot).

    Raises:
        ValueError: naming the argument, for fewer than two waypoints, non-finite ones,
            repeated consecutive waypoints, a non-positive speed or turn rate, or a negative
            dwell.
    """
    w = _finite_array("waypoints", waypoints, (None, 2))
    if w.shape[0] < 2:
        raise ValueError(f"waypoints must hold at least 2 points, got {w.shape[0]}")
    if np.any(np.hypot(*np.diff(w, axis=0).T) <= 0):
        raise ValueError("waypoints must not repeat consecutively")
    sy = None if start_yaw is None else float(start_yaw)
    return Route(waypoints=w, speed=V.positive("speed", speed),
                 turn_rate=V.positive("turn_rate", turn_rate), dwell=_non_negative("dwell", dwell),
                 start_yaw=sy)


def _pose_error(times, duration, sigma_xy, sigma_yaw, tau, rng):
    """First-order Gauss-Markov pose error sampled at ``times`` (a 100 Hz chain, linearly
    interpolated); stationary standard deviations ``sigma_xy`` (m), ``sigma_yaw`` (rad)."""
    dt = 0.01
    n = int(math.ceil(duration / dt)) + 2
    phi = math.exp(-dt / tau)
    sig = np.array([sigma_xy, sigma_xy, sigma_yaw])
    w = rng.normal(0.0, 1.0, (n, 3)) * sig * math.sqrt(1.0 - phi * phi)
    e = np.empty((n, 3))
    e[0] = rng.normal(0.0, 1.0, 3) * sig
    for i in range(1, n):  # a loop over time steps
        e[i] = phi * e[i - 1] + w[i]
    grid = np.arange(n) * dt
    return np.stack([np.interp(times, grid, e[:, j]) for j in range(3)], axis=-1)


# ----------------------------------------------------------------------------------------------
# the log


@dataclass(frozen=True, eq=False)
class SimLog:
    """A time-ordered record of one simulated run (host NumPy arrays).

    Poses are map-frame; ``*_true`` fields are where the sensors really were, the others what
    a mapper receives (equal unless ``pose_noise`` was set).

    Attributes:
        name, seed: the scenario (or ``"custom"``) and the seed.
        duration: length of the run (s).
        world, route, ultrasound, camera: the configuration (``camera`` may be None).
        pose_time: ``(P,)`` float64 times of the robot-pose samples (s).
        pose, pose_true: ``(P, 3)`` float32 robot ``(x, y, yaw)`` (m, m, rad).
        us_time: ``(K,)`` float64 firing times (s), increasing.
        us_sensor: ``(K,)`` int32 sensor index (row of ``ultrasound.mounts``).
        us_range: ``(K,)`` float32 readings (m; ``+inf`` no echo, ``-inf`` too close).
        us_true_range: ``(K,)`` float64 noise-free first-echo range (m; ``+inf`` none).
        us_object: ``(K,)`` int32 index into ``world.objects`` of the echoing object (-1 none).
        us_pose, us_pose_true: ``(K, 3)`` float32 sensor ``(x, y, yaw)`` (m, m, rad).
        cam_time: ``(F,)`` float64 frame times (s), non-decreasing.
        cam_camera: ``(F,)`` int32 camera index (row of ``camera.mounts``).
        cam_frame: ``(F,)`` int32 frame number on the ``camera.rate`` clock.
        cam_points: ``(F, N, 3)`` float32 points in the camera frame (m; x forward, y left,
            z up), zero where ``cam_mask`` is False.
        cam_mask: ``(F, N)`` bool, True for a return.
        cam_pose, cam_pose_true: ``(F, 5)`` float32 camera ``(x, y, z, yaw, pitch)``
            (m, m, m, rad, rad), as :func:`jaxfusion.frames.as_pose_matrix` takes them.
    """

    name: str
    seed: int
    duration: float
    world: World
    route: Route
    ultrasound: UltrasoundArray
    camera: DepthCamera | None
    pose_time: np.ndarray
    pose: np.ndarray
    pose_true: np.ndarray
    us_time: np.ndarray
    us_sensor: np.ndarray
    us_range: np.ndarray
    us_true_range: np.ndarray
    us_object: np.ndarray
    us_pose: np.ndarray
    us_pose_true: np.ndarray
    cam_time: np.ndarray
    cam_camera: np.ndarray
    cam_frame: np.ndarray
    cam_points: np.ndarray
    cam_mask: np.ndarray
    cam_pose: np.ndarray
    cam_pose_true: np.ndarray

    def beams(self, index=None) -> Beams:
        """The ultrasound readings ``index`` (a slice, an index array or None for all) as a
        :class:`jaxfusion.Beams` batch with the reported sensor poses."""
        i = slice(None) if index is None else index
        p = self.us_pose[i]
        us = self.ultrasound
        return make_beams(p[:, 0], p[:, 1], p[:, 2], self.us_range[i], min_range=us.min_range,
                          max_range=us.max_range, fov=us.fov)

    def events(self) -> list[tuple[float, str, int]]:
        """Every reading and frame in time order: ``(time, "us" | "cam", index)``; at equal
        times camera frames come first."""
        ev = [(float(t), "us", i) for i, t in enumerate(self.us_time)]
        ev += [(float(t), "cam", i) for i, t in enumerate(self.cam_time)]
        return sorted(ev, key=lambda e: (e[0], e[1] != "cam", e[2]))


def simulate(world: World, route: Route, ultrasound: UltrasoundArray, camera: DepthCamera | None,
             *, duration: float | None = None, seed: int = 0, pose_noise=(0.0, 0.0),
             pose_noise_tau: float = 2.0, pose_rate: float = 30.0, name: str = "custom") -> SimLog:
    """Drive the robot along ``route`` and record every sensor (see the module docs).

    Args:
        world, route, ultrasound, camera: the configuration (``camera=None``: no frames).
        duration: seconds to simulate; default the route's duration.
        seed: seeds independent noise streams for poses, ultrasound and camera.
        pose_noise: ``(sigma_xy, sigma_yaw)`` of the reported-pose error (m, rad); zeros for
            exact poses.
        pose_noise_tau: correlation time of that error (s).
        pose_rate: rate of the logged robot poses (Hz).
        name: recorded in the log.

    Returns:
        A :class:`SimLog`.

    Raises:
        ValueError: naming the argument, for a wrong configuration type, a non-positive
            duration, rate or time constant, negative pose noise, or a non-integer seed.
    """
    if not isinstance(world, World):
        raise ValueError(f"world must be a World, got {type(world).__name__}")
    if not isinstance(route, Route):
        raise ValueError(f"route must be a Route, got {type(route).__name__}")
    if not isinstance(ultrasound, UltrasoundArray):
        raise ValueError(f"ultrasound must be an UltrasoundArray, got {type(ultrasound).__name__}")
    if camera is not None and not isinstance(camera, DepthCamera):
        raise ValueError(f"camera must be a DepthCamera or None, got {type(camera).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    dur = route.duration if duration is None else V.positive("duration", duration)
    pn = _finite_array("pose_noise", pose_noise, (2,))
    if np.any(pn < 0):
        raise ValueError(f"pose_noise must be >= 0, got {tuple(pn)}")
    tau = V.positive("pose_noise_tau", pose_noise_tau)
    prate = V.positive("pose_rate", pose_rate)
    r_pose, r_us, r_cam = (np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(3))

    noisy = bool(np.any(pn > 0))
    pose_seed = int(r_pose.integers(0, 2**63 - 1))

    def reported(times, true):
        """True poses plus the pose error; the same error path (seed) at every time."""
        if not noisy:
            return true
        err = _pose_error(times, dur, pn[0], pn[1], tau, np.random.default_rng(pose_seed))
        out = true + err
        out[:, 2] = _wrap(out[:, 2])
        return out

    # robot poses
    pose_time = np.arange(0.0, dur, 1.0 / prate)
    pose_true = route.pose_at(pose_time)
    pose_rep = reported(pose_time, pose_true)

    # ultrasound: sequential firing, round robin
    n = ultrasound.n
    us_time = np.arange(0.0, dur, 1.0 / (ultrasound.rate * n))
    us_sensor = (np.arange(us_time.shape[0]) % n).astype(np.int32)
    rob_true = route.pose_at(us_time)
    rob_rep = reported(us_time, rob_true)
    mounts = ultrasound.mounts[us_sensor]
    us_pose_true = sensor_poses(rob_true, mounts)
    us_pose = sensor_poses(rob_rep, mounts)
    us_range, us_true_range, us_obj = ultrasound_ranges(world, ultrasound, us_pose_true, r_us)

    # camera frames (a loop over time steps)
    if camera is None:
        npts = 0
        cam_time = np.zeros(0)
        cam_camera = cam_frame = np.zeros(0, np.int32)
    else:
        npts = camera.n_points
        frames = np.arange(0, int(math.ceil(dur * camera.rate)), camera.frame_every)
        frames = frames[frames / camera.rate < dur]
        m = camera.mounts.shape[0]
        cam_frame = np.repeat(frames, m).astype(np.int32)
        cam_camera = np.tile(np.arange(m), frames.shape[0]).astype(np.int32)
        cam_time = cam_frame / camera.rate
    f = cam_time.shape[0]
    cam_points = np.zeros((f, npts, 3), np.float32)
    cam_mask = np.zeros((f, npts), bool)
    cam_pose_true = np.zeros((f, 5))
    cam_pose = np.zeros((f, 5))
    if f:
        rob_true = route.pose_at(cam_time)
        rob_rep = reported(cam_time, rob_true)
        for c in range(camera.mounts.shape[0]):
            sel = cam_camera == c
            cam_pose_true[sel] = camera_poses(rob_true[sel], camera.mounts[c])
            cam_pose[sel] = camera_poses(rob_rep[sel], camera.mounts[c])
        for i in range(f):
            cam_points[i], cam_mask[i] = render_frame(world, camera, cam_pose_true[i], r_cam)

    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    return SimLog(name=name, seed=int(seed), duration=float(dur), world=world, route=route,
                  ultrasound=ultrasound, camera=camera, pose_time=pose_time, pose=f32(pose_rep),
                  pose_true=f32(pose_true), us_time=us_time, us_sensor=us_sensor,
                  us_range=us_range, us_true_range=us_true_range, us_object=us_obj,
                  us_pose=f32(us_pose), us_pose_true=f32(us_pose_true), cam_time=cam_time,
                  cam_camera=cam_camera, cam_frame=cam_frame, cam_points=cam_points,
                  cam_mask=cam_mask, cam_pose=f32(cam_pose), cam_pose_true=f32(cam_pose_true))


__all__ = ["OPAQUE", "TRANSPARENT", "MATERIAL_NAMES", "SPECULAR_MODES", "PANE_MAX_INCIDENCE",
           "WorldObject", "make_object", "wall", "pane", "box", "World", "make_world",
           "cast_rays", "DEFAULT_US_MOUNTS", "UltrasoundArray", "ultrasound_array",
           "sensor_poses", "ultrasound_ranges", "DEFAULT_CAMERA_YAWS", "DEFAULT_CAMERA_MOUNTS", "DepthCamera",
           "depth_camera", "cone_coverage", "camera_poses", "render_frame", "Route", "make_route", "SimLog",
           "simulate"]
