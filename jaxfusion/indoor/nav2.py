"""Nav2-exact range layer: ROS 2 Nav2's ``nav2_costmap_2d::RangeSensorLayer`` (and ROS 1
``range_sensor_layer``) reproduced cell for cell, as a pure JAX kernel scanned over readings.

What is reproduced (see :mod:`jaxfusion.reference.nav2_numpy` for the line-by-line port):

* the layer's probability map, stored as uint8 cost ``c = (uint8)(p * 254)``, 127 initially;
* per reading (``processRangeMsg``): a fixed ranger (``min_range == max_range``) must send
  ``-inf`` (object: marks at ``min_range``) or ``+inf`` (no object: clears the cone, only with
  ``clear_on_max_reading``), any other value is dropped; a variable ranger's reading outside
  ``[min_range, max_range]`` is dropped, and one ``>= max_range`` clears the cone with
  ``clear_on_max_reading`` (sensor probability 0 everywhere in the cone);
* ``updateCostmap``: the cell holding the reading's end point is set to 233 first, then every
  cell of the integer bounding box of the sensor origin O and the corners
  ``O + 1.2 d (cos(yaw -/+ fov/2), sin(yaw -/+ fov/2))`` (``(int)`` casts, clipped to the grid),
  or with ``inflate_cone < 1`` only those passing the C++'s integer barycentric test, gets the
  Bayes update ``s p / (s p + (1 - s)(1 - p))`` with the sensor model evaluated at the cell
  centre;
* ``LayeredCostmap::updateMap`` + ``updateCosts`` once per reading: the master costmap is reset to
  its default (255 with ``track_unknown_space``, else 0) over the touched bounds and then gets 254
  where the probability cost is ``> to_cost(mark_threshold)``, 0 where it is
  ``< to_cost(clear_threshold)``.

Exactness needs float64 (``jax.enable_x64`` inside :func:`nav2_range_costmap`): the uint8
truncation sits on integer boundaries (a cell with sensor probability exactly 0.5 keeps its cost
only because ``(c / 254) * 254`` happens to round back to ``c`` in double), so float32 would drift.
Three more things are needed for bit-identical doubles on CPU: XLA fuses ``a * b + c`` into a
fused multiply-add, which the C++ (a generic x86-64 build) does not, so every such product passes
through :func:`_rounded` (a bit-XOR with a run-time zero that the compiler cannot see through);
XLA rewrites ``x / scalar`` as ``x * (1 / scalar)``, so divisors are made run-time arrays the
same way; and XLA's own ``tanh`` differs from glibc's by a few ulps, so glibc's algorithm is
written out (:func:`_tanh_glibc`).  ``sin``, ``cos``, ``atan2``, ``sqrt`` and ``fmod`` from XLA's CPU backend
equal the C library's.  On GPU the transcendental functions differ in the last bits.

Sparse, and still sequential: the sensor model is evaluated only on each reading's candidate
cells (a superset of those inside the cone and nearer than ``r + dr``; elsewhere it is exactly
0.5, which leaves every cost as it is), found per window row as the run where the row crosses
the sector, cut into segments of 8 cells, in blocks of 16 segments, as many as the reading's
own candidates fill (a loop with a run-time trip count, so one body compiles whatever the range),
so a 0.5 m reading does not pay for a 3 m one; a block finds its segments' rows by comparing
them with the rows' cumulative segment counts, so a reading's cost goes with its own cells, not
with the widest reading's budget; a clearing reading runs the same blocks over its visited cells
with sensor probability 0;
a scan applies the readings' end-point marks and Bayes updates in order, so readings whose cones
overlap compose exactly as Nav2 applies them one after another.

Ambiguities resolved: each reading is its own update cycle; a cone wholly at negative cell
indices (where the C++ casts a negative bound to unsigned and loops ~forever) updates nothing;
``(int)`` casts outside the int32 range are clipped; the sensor-to-map transform is what tf2
computes for a frame rotated by ``tf2::Quaternion::setRPY(0, 0, yaw)``.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float, Int, UInt8

from jaxfusion import _validate as V
from jaxfusion.codes import FREE_COST as FREE
from jaxfusion.codes import LETHAL, NO_INFORMATION
from jaxfusion.core.grid import Grid

_SENSOR_TYPES = ("ALL", "VARIABLE", "FIXED")
_DBL_MAX = float(np.finfo(np.float64).max)
#: candidate cells a reading updates per loop step (see :func:`_run`)
BLOCK = 128
#: a block is BLOCK // SEGMENT segments, each SEGMENT consecutive cells of one row's run
SEGMENT = 8


def _to_cost(p: float) -> int:
    return int(p * 254.0)


class Nav2RangeParams(eqx.Module):
    """Parameters of the Nav2 range layer (names and defaults as ``nav2_costmap_2d``).

    Attributes:
        phi: ``phi_v`` of the sensor model (m): range at which the radial weight
            ``delta = (1 - tanh(2 (phi - phi_v))) / 2`` is one half.
        inflate_cone: 1 (default) updates the whole bounding box of the cone; below 1 only cells
            passing the C++'s barycentric test, inflated by this fraction of the triangle area.
        clear_threshold: probability below which a cell is FREE (0) in the master costmap.
        mark_threshold: probability above which a cell is LETHAL (254) in the master costmap.
        clear_on_max_reading: clear the cone on a max-range (or ``+inf`` fixed) reading.
        input_sensor_type: ``"ALL"`` (fixed when ``min_range == max_range``), ``"VARIABLE"`` or
            ``"FIXED"``.
        track_unknown_space: master default 255 (unknown) if True, 0 (free) if False, as
            ``LayeredCostmap``; cells neither marked nor cleared keep the default.

    Raises:
        ValueError: naming the parameter, for thresholds outside (0, 1), ``clear_threshold >=
            mark_threshold``, non-finite ``phi`` / ``inflate_cone`` or an unknown sensor type.
    """

    phi: float = eqx.field(static=True, default=1.2)
    inflate_cone: float = eqx.field(static=True, default=1.0)
    clear_threshold: float = eqx.field(static=True, default=0.2)
    mark_threshold: float = eqx.field(static=True, default=0.8)
    clear_on_max_reading: bool = eqx.field(static=True, default=False)
    input_sensor_type: str = eqx.field(static=True, default="ALL")
    track_unknown_space: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        for name in ("phi", "inflate_cone"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
        clear = V.probability("clear_threshold", self.clear_threshold)
        mark = V.probability("mark_threshold", self.mark_threshold)
        if clear >= mark:
            raise ValueError(f"clear_threshold must be < mark_threshold, got clear_threshold="
                             f"{clear!r} and mark_threshold={mark!r}")
        if self.input_sensor_type not in _SENSOR_TYPES:
            raise ValueError(f"input_sensor_type must be one of {_SENSOR_TYPES}, "
                             f"got {self.input_sensor_type!r}")


# ---------------------------------------------------------------- exact float64 helpers


def _rounded(x: Float[Array, "..."], fence: Int[Array, ""]) -> Float[Array, "..."]:
    """``x`` unchanged (``fence`` is a run-time 0), but opaque to FMA contraction.

    XLA's CPU backend always allows ``a * b + c`` to become one fused multiply-add; the C++
    rounds the product first.  XOR-ing the product's bits with a value the compiler cannot prove
    to be 0 keeps the product a separately rounded double.
    """
    bits = lax.bitcast_convert_type(x, jnp.int64) ^ fence
    return lax.bitcast_convert_type(bits, jnp.float64)


def _high_word(x: Float[Array, "..."]) -> Int[Array, "..."]:
    """High 32 bits of a float64, as int64 (sign bit included)."""
    bits = lax.bitcast_convert_type(x, jnp.uint64)
    return (bits >> jnp.uint64(32)).astype(jnp.int64)


def _pow2(k: Int[Array, "..."]) -> Float[Array, "..."]:
    """Exactly ``2.0 ** k`` for integer ``k`` in [-1022, 1023]."""
    k = jnp.clip(k, -1022, 1023)
    return lax.bitcast_convert_type(((k + 1023) << 52).astype(jnp.int64), jnp.float64)


_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INVLN2 = 1.44269504088896338700e+00
_Q = (1.0, -3.33333333333331316428e-02, 1.58730158725481460165e-03,
      -7.93650757867487942473e-05, 4.00821782732936239552e-06, -2.01099218183624371326e-07)


def _expm1_glibc(x: Float[Array, "..."], fence: Int[Array, ""]) -> Float[Array, "..."]:
    """glibc's double ``expm1`` (fdlibm ``s_expm1.c``), branch-free, for finite ``x < 709``."""
    rn = lambda v: _rounded(v, fence)  # noqa: E731
    hx_signed = _high_word(x)
    negative = (hx_signed & 0x80000000) != 0
    hx = hx_signed & 0x7FFFFFFF
    # argument reduction: x = k ln2 + r (+ c)
    small_k = hx < 0x3FF0A2B2  # |x| < 1.5 ln2 -> k = +-1
    k_general = jnp.trunc(rn(_INVLN2 * x) + jnp.where(negative, -0.5, 0.5))
    t_k = k_general
    hi_g = x - rn(t_k * _LN2_HI)
    lo_g = t_k * _LN2_LO
    hi_1 = jnp.where(negative, x + _LN2_HI, x - _LN2_HI)
    lo_1 = jnp.where(negative, -_LN2_LO, _LN2_LO)
    k_1 = jnp.where(negative, -1.0, 1.0)
    hi = jnp.where(small_k, hi_1, hi_g)
    lo = jnp.where(small_k, lo_1, lo_g)
    k_f = jnp.where(small_k, k_1, k_general)
    reduce = hx > 0x3FD62E42  # |x| > 0.5 ln2
    xr_reduced = hi - lo
    c_reduced = (hi - xr_reduced) - lo
    xr = jnp.where(reduce, xr_reduced, x)
    c = jnp.where(reduce, c_reduced, 0.0)
    k = jnp.where(reduce, k_f, 0.0).astype(jnp.int64)
    # primary range
    hfx = 0.5 * xr
    hxs = xr * hfx
    r1a = _Q[0] + rn(hxs * _Q[1])
    h2 = hxs * hxs
    r2a = _Q[2] + rn(hxs * _Q[3])
    h4 = h2 * h2
    r3a = _Q[4] + rn(hxs * _Q[5])
    r1 = (r1a + rn(h2 * r2a)) + rn(h4 * r3a)
    t = 3.0 - rn(r1 * hfx)
    e = hxs * ((r1 - t) / (6.0 - rn(xr * t)))
    out_k0 = xr - (rn(xr * e) - hxs)
    e2 = rn(xr * (e - c)) - c
    e2 = e2 - hxs
    out_km1 = rn(0.5 * (xr - e2)) - 0.5
    out_k1 = jnp.where(xr < -0.25, -2.0 * (e2 - (xr + 0.5)), 1.0 + rn(2.0 * (xr - e2)))
    scale = _pow2(k)
    out_far = rn((1.0 - (e2 - xr)) * scale) - 1.0
    out_lt20 = ((1.0 - _pow2(-k)) - (e2 - xr)) * scale
    out_ge20 = ((xr - (e2 + _pow2(-k))) + 1.0) * scale
    out = jnp.where(k < 20, out_lt20, out_ge20)
    out = jnp.where((k <= -2) | (k > 56), out_far, out)
    out = jnp.where(k == 1, out_k1, out)
    out = jnp.where(k == -1, out_km1, out)
    out = jnp.where(k == 0, out_k0, out)
    out = jnp.where(~reduce & (hx < 0x3C900000), x, out)  # |x| < 2**-54
    return jnp.where(negative & (hx >= 0x4043687A), -1.0, out)  # x < -56 ln2


def _tanh_glibc(x: Float[Array, "..."], fence: Int[Array, ""]) -> Float[Array, "..."]:
    """glibc's double ``tanh`` (fdlibm ``s_tanh.c``), branch-free, for finite ``x``."""
    ix = _high_word(x) & 0x7FFFFFFF
    ax = jnp.abs(x)
    ge1 = ix >= 0x3FF00000
    t = _expm1_glibc(jnp.where(ge1, 2.0 * ax, -2.0 * ax), fence)
    z = jnp.where(ge1, 1.0 - 2.0 / (t + 2.0), -t / (t + 2.0))
    z = jnp.where(ix >= 0x40360000, 1.0, z)  # |x| >= 22
    z = jnp.where(x > 0.0, z, -z)
    z = jnp.where(ix < 0x3C800000, x * (1.0 + x), z)  # |x| < 2**-55 (and +-0)
    return jnp.where(x == 0.0, x, z)


def _int_cast(v: Float[Array, "..."]) -> Int[Array, "..."]:
    """C++ ``(int)v``: truncation toward zero, clipped to int32 where the C++ is undefined."""
    return jnp.clip(jnp.trunc(v), -2.0**31, 2.0**31 - 1).astype(jnp.int64)


def _normalize_angle(a: Float[Array, "..."]) -> Float[Array, "..."]:
    """``angles::normalize_angle`` (ROS 2): ``fmod(a + pi, 2 pi)`` shifted into (-pi, pi]."""
    r = jnp.fmod(a + math.pi, 2.0 * math.pi)
    return jnp.where(r <= 0.0, r + math.pi, r - math.pi)


# ---------------------------------------------------------------- the per-reading kernel


class _Static(eqx.Module):
    """Static geometry of one run: grid shape and resolution, window shape, layer parameters."""

    shape: tuple[int, int] = eqx.field(static=True)
    resolution: float = eqx.field(static=True)
    window: tuple[int, int] = eqx.field(static=True)
    params: Nav2RangeParams = eqx.field(static=True)


class _Geometry(eqx.Module):
    """Per-reading scalars of ``processRangeMsg`` / ``updateCostmap`` (all arrays, vmappable)."""

    run: Bool[Array, ""]
    clear: Bool[Array, ""]
    r: Float[Array, ""]
    max_angle: Float[Array, ""]
    ox: Float[Array, ""]
    oy: Float[Array, ""]
    theta: Float[Array, ""]
    t_in: Bool[Array, ""]
    t_ix: Int[Array, ""]
    t_iy: Int[Array, ""]
    o_x: Int[Array, ""]
    o_y: Int[Array, ""]
    a_x: Int[Array, ""]
    a_y: Int[Array, ""]
    b_x: Int[Array, ""]
    b_y: Int[Array, ""]
    bx0: Int[Array, ""]
    by0: Int[Array, ""]
    bx1: Int[Array, ""]
    by1: Int[Array, ""]
    no_wrap: Bool[Array, ""]
    x_start: Int[Array, ""]
    y_start: Int[Array, ""]
    rect: Int[Array, " 5"]


def _geometry(pose, message, origin, fence, static: _Static) -> _Geometry:
    """``processRangeMsg`` up to the cell loop: what is dropped or cleared, the cone's corners,
    its integer bounding box, the end-point cell and the master region of the update cycle."""
    p = static.params
    sy, sx = static.shape
    wy, wx_ = static.window
    rn = lambda v: _rounded(v, fence)  # noqa: E731
    res = static.resolution
    res_div = rn(jnp.float64(res))
    orx, ory = origin[0], origin[1]

    # processRangeMsg / processFixedRangeMsg / processVariableRangeMsg, in float32 like the msg
    r32, rmin, rmax, fov = message[0], message[1], message[2], message[3]
    if p.input_sensor_type == "ALL":
        fixed = rmin == rmax
    else:
        fixed = jnp.asarray(p.input_sensor_type == "FIXED")
    is_inf = jnp.isinf(r32)
    fixed_run = is_inf & ((r32 < 0) | p.clear_on_max_reading)
    fixed_clear = is_inf & (r32 > 0)
    var_run = ~((r32 < rmin) | (r32 > rmax))
    var_clear = (r32 >= rmax) & p.clear_on_max_reading
    run = jnp.where(fixed, fixed_run, var_run)
    clear = jnp.where(fixed, fixed_clear, var_clear)
    r = jnp.where(fixed, rmin, r32).astype(jnp.float64)
    r = jnp.where(run, r, 1.0)  # keep dropped readings finite; they change nothing
    max_angle = (fov / jnp.float32(2)).astype(jnp.float64)

    # tf2: sensor-frame points (0, 0, 0) and (range, 0, 0) into the map frame
    x, y, yaw = pose[0], pose[1], pose[2]
    qz, qw = jnp.sin(yaw * 0.5), jnp.cos(yaw * 0.5)
    s = 2.0 / (rn(qz * qz) + rn(qw * qw))
    zs = qz * s
    m00 = 1.0 - rn(qz * zs)
    m10 = rn(qw * zs)
    ox, oy = rn(m00 * 0.0) + x, rn(m10 * 0.0) + y
    tx, ty = rn(m00 * r) + x, rn(m10 * r) + y
    dx, dy = tx - ox, ty - oy
    theta = jnp.arctan2(dy, dx)
    d = jnp.sqrt(rn(dx * dx) + rn(dy * dy))

    # the end point cell is set to 233 before the update (worldToMap, bounds checked)
    t_ix, t_iy = _int_cast((tx - orx) / res_div), _int_cast((ty - ory) / res_div)
    t_in = (tx >= orx) & (ty >= ory) & (t_ix < sx) & (t_iy < sy) & run
    t_ixc, t_iyc = jnp.clip(t_ix, 0, sx - 1), jnp.clip(t_iy, 0, sy - 1)

    # integer bounds: origin and the two cone corners at 1.2 d (worldToMapNoBounds)
    o_x, o_y = _int_cast((ox - orx) / res_div), _int_cast((oy - ory) / res_div)
    a_wx = ox + rn(rn(jnp.cos(theta - max_angle) * d) * 1.2)
    a_wy = oy + rn(rn(jnp.sin(theta - max_angle) * d) * 1.2)
    b_wx = ox + rn(rn(jnp.cos(theta + max_angle) * d) * 1.2)
    b_wy = oy + rn(rn(jnp.sin(theta + max_angle) * d) * 1.2)
    a_x, a_y = _int_cast((a_wx - orx) / res_div), _int_cast((a_wy - ory) / res_div)
    b_x, b_y = _int_cast((b_wx - orx) / res_div), _int_cast((b_wy - ory) / res_div)
    bx0 = jnp.maximum(0, jnp.minimum(o_x, jnp.minimum(a_x, b_x)))
    by0 = jnp.maximum(0, jnp.minimum(o_y, jnp.minimum(a_y, b_y)))
    bx1 = jnp.minimum(sx, jnp.maximum(o_x, jnp.maximum(a_x, b_x)))
    by1 = jnp.minimum(sy, jnp.maximum(o_y, jnp.maximum(a_y, b_y)))
    no_wrap = (bx1 >= 0) & (by1 >= 0)

    # touched bounds -> the master region of this update cycle (worldToMapEnforceBounds)
    inf = jnp.inf
    min_x = jnp.minimum(jnp.minimum(ox, jnp.where(t_in, tx, inf)), jnp.minimum(a_wx, b_wx))
    min_y = jnp.minimum(jnp.minimum(oy, jnp.where(t_in, ty, inf)), jnp.minimum(a_wy, b_wy))
    max_x = jnp.maximum(jnp.maximum(ox, jnp.where(t_in, tx, -inf)), jnp.maximum(a_wx, b_wx))
    max_y = jnp.maximum(jnp.maximum(oy, jnp.where(t_in, ty, -inf)), jnp.maximum(a_wy, b_wy))
    min_x, min_y = jnp.where(run, min_x, _DBL_MAX), jnp.where(run, min_y, _DBL_MAX)
    max_x, max_y = jnp.where(run, max_x, -_DBL_MAX), jnp.where(run, max_y, -_DBL_MAX)

    def enforce(w, o, n):
        inside = _int_cast(jnp.clip((w - o) / res_div, -2.0**40, 2.0**40))
        return jnp.where(w < o, 0, jnp.where(w > rn(res * float(n)) + o, n - 1, inside))

    x0 = jnp.maximum(0, enforce(min_x, orx, sx))
    y0 = jnp.maximum(0, enforce(min_y, ory, sy))
    xn = jnp.minimum(sx, enforce(max_x, orx, sx) + 1)
    yn = jnp.minimum(sy, enforce(max_y, ory, sy) + 1)
    nonempty = ~((xn < x0) | (yn < y0))
    rect = jnp.stack([x0, xn, y0, yn, nonempty.astype(jnp.int64)])
    return _Geometry(run=run, clear=clear, r=r, max_angle=max_angle, ox=ox, oy=oy, theta=theta,
                     t_in=t_in, t_ix=t_ixc, t_iy=t_iyc, o_x=o_x, o_y=o_y, a_x=a_x, a_y=a_y,
                     b_x=b_x, b_y=b_y, bx0=bx0, by0=by0, bx1=bx1, by1=by1, no_wrap=no_wrap,
                     x_start=jnp.clip(bx0, 0, sx - wx_), y_start=jnp.clip(by0, 0, sy - wy),
                     rect=rect)


def _window_cells(g: _Geometry, static: _Static):
    """Cell indices ``(cx (1, wx), cy (wy, 1))`` of the reading's window and the mask of the
    cells ``updateCostmap`` visits (bounding box, grid, and the C++'s triangle test)."""
    p = static.params
    sy, sx = static.shape
    wy, wx_ = static.window
    cx = (g.x_start + jnp.arange(wx_, dtype=jnp.int64)).reshape(1, wx_)
    cy = (g.y_start + jnp.arange(wy, dtype=jnp.int64)).reshape(wy, 1)
    mask = ((cx >= g.bx0) & (cx <= g.bx1) & (cx < sx) & (cy >= g.by0) & (cy <= g.by1)
            & (cy < sy))
    mask = mask & g.run & g.no_wrap
    if p.inflate_cone < 1.0:
        mask = mask & _in_triangle(g, cx, cy, p)
    return cx, cy, mask


def _in_triangle(g: _Geometry, cx, cy, p: Nav2RangeParams):
    """The C++'s integer barycentric test of ``inflate_cone < 1`` at cells ``(cx, cy)``."""
    a_x, a_y, b_x, b_y, o_x, o_y = g.a_x, g.a_y, g.b_x, g.b_y, g.o_x, g.o_y
    w0 = (b_x - a_x) * (cy - a_y) - (b_y - a_y) * (cx - a_x)
    w1 = (o_x - b_x) * (cy - b_y) - (o_y - b_y) * (cx - b_x)
    w2 = (a_x - o_x) * (cy - o_y) - (a_y - o_y) * (cx - o_x)
    twice = a_x * (b_y - o_y) + b_x * (o_y - a_y) + o_x * (a_y - b_y)
    area = jnp.abs(twice.astype(jnp.float64) / 2.0).astype(jnp.float32)
    bcciath = -(jnp.float32(p.inflate_cone) * area)
    return ((w0.astype(jnp.float32) >= bcciath) & (w1.astype(jnp.float32) >= bcciath)
            & (w2.astype(jnp.float32) >= bcciath))


def _cell_offsets(g: _Geometry, cx, cy, origin, fence, static: _Static):
    """``mapToWorld`` cell centres relative to the sensor origin, and their distance ``phi``."""
    rn = lambda v: _rounded(v, fence)  # noqa: E731
    res = static.resolution
    wxc = origin[0] + rn((cx.astype(jnp.float64) + 0.5) * res)
    wyc = origin[1] + rn((cy.astype(jnp.float64) + 0.5) * res)
    ddx, ddy = wxc - g.ox, wyc - g.oy
    return ddx, ddy, jnp.sqrt(rn(ddx * ddx) + rn(ddy * ddy))


def _sensor(g: _Geometry, ddx, ddy, phi, fence, fences, static: _Static):
    """``sensor_model(r, phi, theta)`` at cells with offsets ``(ddx, ddy)`` (``clear`` ignored).

    ``fences`` is an int64 run-time zero array of the cells' shape: divisors are made arrays of
    that shape so that XLA keeps the IEEE quotient (see the module docstring)."""
    rn = lambda v: _rounded(v, fence)  # noqa: E731
    div = lambda v: _rounded(jnp.broadcast_to(v, fences.shape), fences)  # noqa: E731
    res, r, max_angle = static.resolution, g.r, g.max_angle
    cell_theta = _normalize_angle(jnp.arctan2(ddy, ddx) - g.theta)
    q = cell_theta / div(max_angle)
    gamma = jnp.where(jnp.abs(cell_theta) > max_angle, 0.0, 1.0 - rn(q * q))
    delta = 1.0 - (1.0 + _tanh_glibc(2.0 * (phi - static.params.phi), fence)) / 2.0
    lbda = delta * gamma
    dr = rn(res * r)
    two_dr = rn((2.0 * res) * r)
    s1 = (1.0 - lbda) * 0.5
    q2 = (phi - (r - two_dr)) / div(dr)
    s2 = rn(rn(lbda * 0.5) * rn(q2 * q2)) + rn((1.0 - lbda) * 0.5)
    jj = (r - phi) / div(dr)
    s3 = rn(lbda * ((1.0 - rn(0.5 * rn(jj * jj))) - 0.5)) + 0.5
    return jnp.where((phi >= 0.0) & (phi < r - two_dr), s1,
                     jnp.where(phi < r - dr, s2, jnp.where(phi < r + dr, s3, 0.5)))


def _bayes(sensor, win, fence, fences):
    """``update_cell``'s Bayes update of the uint8 probability costs ``win`` by ``sensor``."""
    rn = lambda v: _rounded(v, fence)  # noqa: E731
    prior = win.astype(jnp.float64) / _rounded(jnp.broadcast_to(jnp.float64(254.0), fences.shape),
                                               fences)
    prob_occ = rn(sensor * prior)
    prob_not = rn((1.0 - sensor) * (1.0 - prior))
    new_prob = prob_occ / (prob_occ + prob_not)
    return jnp.clip(jnp.trunc(new_prob * 254.0), 0.0, 254.0).astype(jnp.uint8)


def _mark_end(prob, g: _Geometry):
    """The end point's cell is set to 233 before the cone update."""
    old = prob[g.t_iy, g.t_ix]
    return prob.at[g.t_iy, g.t_ix].set(jnp.where(g.t_in, jnp.uint8(233), old))


def nav2_range_update(prob: UInt8[Array, "H W"], pose: Float[Array, " 3"],
                      message: Float[Array, " 4"], origin: Float[Array, " 2"],
                      fences: Int[Array, "wy wx"], static: _Static
                      ) -> tuple[UInt8[Array, "H W"], Int[Array, " 5"]]:
    """One ``processRangeMsg`` on the probability-cost map; pure, un-jitted, float64.

    Every window cell is evaluated; :func:`nav2_range_costmap` runs the same arithmetic on each
    reading's candidate cells only (elsewhere the sensor model is exactly 0.5).

    Args:
        prob: ``(H, W)`` uint8 probability costs (``p * 254``), indexed ``[iy, ix]``.
        pose: ``(3,)`` float64 sensor pose ``(x m, y m, yaw rad)`` in the map frame.
        message: ``(4,)`` float32 ``(range, min_range, max_range, field_of_view)`` (m, m, m, rad).
        origin: ``(2,)`` float64 world position (m) of the corner of cell 0.
        fences: int64 run-time zeros of the window's shape (see :func:`_rounded`).
        static: grid shape/resolution, window shape and :class:`Nav2RangeParams`.

    Returns:
        ``(prob, rect)``: the updated map and the master-costmap region this update cycle resets
        and recomputes, ``(x0, xn, y0, yn, nonempty)`` with cells ``[x0, xn) x [y0, yn)``.
    """
    wy, wx_ = static.window
    fence = fences[0, 0]
    g = _geometry(pose, message, origin, fence, static)
    prob = _mark_end(prob, g)
    win = lax.dynamic_slice(prob, (g.y_start, g.x_start), (wy, wx_))
    cx, cy, mask = _window_cells(g, static)
    ddx, ddy, phi = _cell_offsets(g, cx, cy, origin, fence, static)
    sensor = jnp.where(g.clear, 0.0, _sensor(g, ddx, ddy, phi, fence, fences, static))
    cost = _bayes(sensor, win, fence, fences)
    prob = lax.dynamic_update_slice(prob, jnp.where(mask, cost, win), (g.y_start, g.x_start))
    return prob, g.rect


def nav2_master(prob: UInt8[Array, "H W"], touched: Bool[Array, "H W"],
                params: Nav2RangeParams) -> UInt8[Array, "H W"]:
    """Master costmap from the probability costs (``updateCosts``) over the touched cells.

    Args:
        prob: ``(H, W)`` uint8 probability costs.
        touched: ``(H, W)`` cells inside some update cycle's bounds.
        params: thresholds and ``track_unknown_space``.

    Returns:
        ``(H, W)`` uint8: 254 where ``prob > to_cost(mark)``, 0 where ``prob < to_cost(clear)``
        (on touched cells), the default (255 or 0) elsewhere.
    """
    default = jnp.uint8(NO_INFORMATION if params.track_unknown_space else FREE)
    mark = jnp.uint8(_to_cost(params.mark_threshold))
    clear = jnp.uint8(_to_cost(params.clear_threshold))
    value = jnp.where(prob > mark, jnp.uint8(LETHAL), jnp.where(prob < clear, jnp.uint8(FREE),
                                                                   default))
    value = jnp.where(prob == NO_INFORMATION, default, value)
    return jnp.where(touched, value, default)


def _touched(rects: Int[Array, "N 5"], shape: tuple[int, int]) -> Bool[Array, "H W"]:
    """Union of the cycles' rectangles ``[x0, xn) x [y0, yn)`` via a 2D difference array."""
    sy, sx = shape
    x0, xn, y0, yn, w = (rects[:, i] for i in range(5))
    w = w.astype(jnp.int32)
    diff = jnp.zeros((sy + 1, sx + 1), jnp.int32)
    diff = diff.at[y0, x0].add(w).at[y0, xn].add(-w).at[yn, x0].add(-w).at[yn, xn].add(w)
    count = jnp.cumsum(jnp.cumsum(diff, axis=0), axis=1)
    return count[:sy, :sx] > 0


def _row_runs(g: _Geometry, origin, static: _Static) -> tuple[Int[Array, " wy"], Int[Array, " wy"]]:
    """Each window row's run of cells to update, as ``(first, count)`` (int32): the run's first
    column (a map index) and its length, 0 for rows with nothing to update.

    For a clearing reading the runs are the visited cells (bounding box, grid and window, the
    whole row); otherwise a superset of the cells where the sensor model may differ from 0.5:
    visited, with the centre inside the sector of radius ``r + dr`` and half-angle
    ``max_angle`` (slightly widened).  Every other visited cell has ``gamma = 0`` or
    ``phi >= r + dr``, where the model is exactly 0.5 and the Bayes update leaves its cost as it
    is, so any superset gives the same map.  Each row's run is where the row's line of cell
    centres crosses the sector (a disc and two half-planes, convex since the half-angle is below
    90 degrees), widened by a cell on each side: ``wy`` scalar evaluations instead of
    ``wy * wx`` cell tests.
    """
    sy, sx = static.shape
    wy, wx_ = static.window
    res = static.resolution
    cy = g.y_start + jnp.arange(wy, dtype=jnp.int64)
    yc = origin[1] + (cy.astype(jnp.float64) + 0.5) * res - g.oy  # row centres, sensor-relative
    big_r = (g.r + res * g.r) * (1.0 + 1e-6) + 1e-6 * res
    half = jnp.sqrt(jnp.maximum(big_r * big_r - yc * yc, 0.0))
    lo, hi = -half, jnp.where(big_r * big_r >= yc * yc, half, -jnp.inf)
    a = g.max_angle * (1.0 + 1e-6) + 1e-9
    wedge = a < (0.5 * math.pi - 1e-6)  # else the disc alone (a superset)
    for ang, sign in ((g.theta - a, 1.0), (g.theta + a, -1.0)):
        # half-plane sign * cross(u, p) >= 0 for p = (t, yc): c0 + c1 t >= 0
        ux, uy = jnp.cos(ang), jnp.sin(ang)
        c0, c1 = sign * ux * yc, -sign * uy
        c1 = jnp.broadcast_to(c1, yc.shape)
        safe = jnp.where(c1 == 0.0, 1.0, c1)
        bound = -c0 / safe
        lo = jnp.where(wedge & (c1 > 0.0), jnp.maximum(lo, bound), lo)
        hi = jnp.where(wedge & (c1 < 0.0), jnp.minimum(hi, bound), hi)
        hi = jnp.where(wedge & (c1 == 0.0) & (c0 < 0.0), -jnp.inf, hi)
    # centres x_c = origin + (cx + 0.5) res in [ox + lo, ox + hi], one cell of margin each side
    u_lo = (g.ox + lo - origin[0]) / res - 0.5
    u_hi = (g.ox + hi - origin[0]) / res - 0.5
    big = 4.0 * (sx + wx_)
    first = jnp.ceil(jnp.clip(u_lo, -big, big)).astype(jnp.int64) - 1
    last = jnp.floor(jnp.clip(u_hi, -big, big)).astype(jnp.int64) + 1
    in_sector = hi >= lo
    # a clearing reading (sensor 0) updates every visited cell of its rows
    first = jnp.where(g.clear, g.bx0, first)
    last = jnp.where(g.clear, g.bx1, last)
    in_sector = in_sector | g.clear
    first = jnp.maximum(first, jnp.maximum(g.bx0, g.x_start))
    last = jnp.minimum(last, jnp.minimum(jnp.minimum(g.bx1, sx - 1), g.x_start + wx_ - 1))
    row_ok = (cy >= g.by0) & (cy <= g.by1) & (cy < sy) & g.run & g.no_wrap
    counts = jnp.where(row_ok & in_sector, jnp.maximum(last - first + 1, 0), 0)
    return first.astype(jnp.int32), counts.astype(jnp.int32)


@eqx.filter_jit
def _run(poses, messages, origin, fences, static: _Static):
    """All readings, bit for bit as one :func:`nav2_range_update` after another: a scan over
    the readings, each marking its end point and then updating only its candidate cells
    (:func:`_row_runs`: the rows' runs across its sector, or its visited cells for a clearing
    reading) in blocks of ``fences.size`` cells, as many as its own count needs (``fences`` is a
    run-time zero array that keeps divisors opaque, see :func:`_rounded`).  The map is carried
    flat with one spare cell at the end that the blocks' padding writes to.  Returns the master
    and probability maps."""
    sy, sx = static.shape
    wy = static.window[0]
    fence = fences[0]
    seg = SEGMENT
    n_seg = fences.shape[0] // seg
    trash = sy * sx

    def block(g, first, count, seg_ends, i, prob):
        # A block is n_seg segments of `seg` consecutive cells of one row's run each (a run
        # is cut into ceil(count / seg) of them; seg_ends counts them cumulatively over rows).
        # A segment's row is #(seg_ends <= s): wy compares a segment, not a cell (a cell-wise
        # lookup, 128 x wy compares a block, ran 12 % slower though the segments' rounding
        # adds 13 % cells; a binary search over the widest reading's budget for every reading
        # took about half of the run time).
        s = i * n_seg + jnp.arange(n_seg, dtype=jnp.int32)
        row = jnp.minimum(jnp.sum(s[:, None] >= seg_ends[None, :], axis=1, dtype=jnp.int32),
                          wy - 1)
        n_row = (count[row] + (seg - 1)) // seg
        at = ((s - (seg_ends[row] - n_row)) * seg)[:, None] + jnp.arange(seg, dtype=jnp.int32)[None, :]
        ok = ((s < seg_ends[-1])[:, None] & (at < count[row][:, None])).reshape(-1)
        kx = (first[row][:, None] + at).reshape(-1)
        ky = jnp.repeat(g.y_start.astype(jnp.int32) + row, seg)
        vals = _sensor(g, *_cell_offsets(g, kx, ky, origin, fence, static), fence, fences, static)
        vals = jnp.where(g.clear, 0.0, vals)
        if static.params.inflate_cone < 1.0:  # cells the triangle test skips keep their cost
            vals = jnp.where(_in_triangle(g, kx.astype(jnp.int64), ky.astype(jnp.int64),
                                          static.params), vals, 0.5)
        # every other visited cell has sensor 0.5, which leaves each cost 0..254 as it is
        # (s p / (s p + (1 - s)(1 - p)) truncates back to c for all c, checked in the tests)
        flat = jnp.where(ok, ky * sx + kx, trash)
        prior = prob.at[flat].get(mode="promise_in_bounds")
        return prob.at[flat].set(_bayes(vals, prior, fence, fences), mode="promise_in_bounds")

    def apply(prob, item):
        g = _geometry(*item, origin, fence, static)
        t = jnp.where(g.t_in, g.t_iy * sx + g.t_ix, trash)  # the end point's cell: 233
        prob = prob.at[t].set(jnp.uint8(233), mode="promise_in_bounds")
        first, count = _row_runs(g, origin, static)
        seg_ends = jnp.cumsum((count + (seg - 1)) // seg)
        n_blk = (seg_ends[-1] + n_seg - 1) // n_seg
        prob = lax.fori_loop(0, n_blk, lambda i, p: block(g, first, count, seg_ends, i, p), prob)
        return prob, g.rect

    prob0 = jnp.full((sy * sx + 1,), _to_cost(0.5), jnp.uint8)
    prob, rects = lax.scan(apply, prob0, (poses, messages))
    prob = prob[:trash].reshape(sy, sx)
    return nav2_master(prob, _touched(rects, static.shape), static.params), prob


def _per_reading(name: str, value, n: int, *, allow_inf: bool) -> np.ndarray:
    a = V.array(name, value, floating=True)
    if a.ndim == 0:
        a = np.full((n,), a)
    if a.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got {a.shape}")
    if np.any(np.isnan(a)):
        raise ValueError(f"{name} must not be NaN, got {a.tolist()[int(np.argmax(np.isnan(a)))]}")
    if not allow_inf and not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a[~np.isfinite(a)][0]}")
    return a


def nav2_range_costmap(poses, ranges, min_range, max_range, field_of_view, grid: Grid,
                       params: Nav2RangeParams | None = None, *, origin=None
                       ) -> tuple[UInt8[Array, "H W"], UInt8[Array, "H W"]]:
    """Nav2's range layer over a sequence of readings, cell for cell (float64 inside).

    Each reading is one ``sensor_msgs/Range`` message followed by one costmap update cycle.

    Args:
        poses: ``(N, 3)`` sensor poses ``(x m, y m, yaw rad)`` in the map frame (float64).
        ranges: ``(N,)`` ``Range.range`` (m); ``+-inf`` allowed (fixed rangers), NaN not.
        min_range: scalar or ``(N,)`` ``Range.min_range`` (m).
        max_range: scalar or ``(N,)`` ``Range.max_range`` (m), ``>= min_range``; equal means a
            fixed-distance ranger, as in Nav2.
        field_of_view: scalar or ``(N,)`` full cone angle (rad), in (0, pi).
        grid: a 2D :class:`~jaxfusion.Grid` (shape ``(H, W)``, resolution in m).
        params: :class:`Nav2RangeParams` (defaults as Nav2).
        origin: optional ``(2,)`` float64 origin (m) overriding ``grid.origin``, which is
            float32; pass it where the origin is not a float32 value (say -10.3) to match the
            C++'s double origin.

    Returns:
        ``(master, prob)``: ``(H, W)`` uint8 master costmap (254 lethal, 0 free, else 255 with
        ``track_unknown_space``, or 0) and the layer's probability costs (``p * 254``), both
        indexed ``[iy, ix]``.  The range fields are rounded to float32 as the message stores them.

    Raises:
        ValueError: naming the argument, for bad shapes, NaN or non-finite values,
            ``max_range < min_range``, a field of view outside (0, pi), a non-positive resolution
            or a grid that is not 2D.
    """
    params = Nav2RangeParams() if params is None else params
    if not isinstance(params, Nav2RangeParams):
        raise ValueError(f"params must be a Nav2RangeParams, got {type(params).__name__}")
    if not isinstance(grid, Grid) or grid.ndim != 2:
        raise ValueError(f"grid must be a 2D Grid, got {grid!r}")
    res = V.positive("resolution", grid.resolution)
    org = np.asarray(grid.origin, np.float64) if origin is None else origin
    org = V.array("origin", org, shape=(2,), finite=True).astype(np.float64)
    pz = V.array("poses", poses, shape=(None, 3), finite=True).astype(np.float64)
    n = pz.shape[0]
    rng = _per_reading("ranges", ranges, n, allow_inf=True).astype(np.float32)
    rmin = _per_reading("min_range", min_range, n, allow_inf=False).astype(np.float32)
    rmax = _per_reading("max_range", max_range, n, allow_inf=False).astype(np.float32)
    fov = _per_reading("field_of_view", field_of_view, n, allow_inf=False).astype(np.float32)
    if np.any(rmax < rmin):
        i = int(np.argmax(rmax < rmin))
        raise ValueError(f"max_range must be >= min_range, got max_range={float(rmax[i])!r} "
                         f"< min_range={float(rmin[i])!r} at reading {i}")
    bad = ~((fov > 0.0) & (fov < math.pi))
    if np.any(bad):
        raise ValueError(f"field_of_view must lie in (0, pi), got {float(fov[bad][0])!r}")
    sy, sx = grid.shape
    default = NO_INFORMATION if params.track_unknown_space else FREE
    if n == 0:
        return (jnp.full((sy, sx), default, jnp.uint8), jnp.full((sy, sx), 127, jnp.uint8))
    # the cone's bounding box spans at most 1.2 d max(1, 2 sin(fov / 2)) metres per axis
    reach = 1.2 * float(np.max(np.abs(rmax))) * max(1.0, 2.0 * math.sin(float(np.max(fov)) / 2.0))
    side = int(math.ceil(reach * (1.0 + 1e-9) / res)) + 3
    static = _Static(shape=(sy, sx), resolution=res, window=(min(side, sy), min(side, sx)),
                     params=params)
    messages = np.stack([rng, rmin, rmax, fov], axis=1)
    # readings padded to a power of two up to a multiple of 64 with readings Nav2 drops, so
    # nearby lengths share one compilation
    chunk = min(64, 1 << (n - 1).bit_length())
    pad = -n % chunk
    pz = np.concatenate([pz, np.zeros((pad, 3))])
    messages = np.concatenate([messages, np.tile(np.float32([-1.0, 0.0, 1.0, 0.5]), (pad, 1))])
    with jax.enable_x64(True):
        master, prob = _run(jnp.asarray(pz, jnp.float64), jnp.asarray(messages, jnp.float32),
                            jnp.asarray(org, jnp.float64),
                            jnp.zeros((BLOCK,), jnp.int64), static)
    return master, prob


__all__ = ["Nav2RangeParams", "nav2_range_costmap", "nav2_range_update", "nav2_master"]
