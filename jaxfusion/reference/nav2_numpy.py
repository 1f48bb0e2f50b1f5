"""Plain-Python port of ROS 2 Nav2's ``nav2_costmap_2d::RangeSensorLayer`` (and ROS 1
``range_sensor_layer``), one cell at a time, in float64 like the C++.

This is the slow reference that :func:`jaxfusion.nav2_range_costmap` is tested against.  It
follows the C++ statement by statement (``processRangeMsg`` -> ``updateCostmap`` ->
``update_cell``, then ``LayeredCostmap::updateMap`` -> ``updateCosts``), with loops over cells.

Numerics, chosen to be what an x86-64 ROS build computes:

* every value is an IEEE double and every operation is rounded on its own (no fused multiply-add,
  as in a generic x86-64 build); ``sensor_msgs/Range`` fields are float32 and are rounded to
  float32 before use, exactly as the message stores them;
* ``sin``, ``cos``, ``atan2``, ``sqrt`` and ``fmod`` come from the C library through :mod:`math`;
* ``tanh`` is glibc's algorithm (``sysdeps/ieee754/dbl-64/s_tanh.c`` on ``s_expm1.c``), written
  out here without fused multiply-adds.  glibc may pick an FMA build of ``expm1`` at run time on
  newer CPUs, which differs from this in the last bit for about 0.1 % of arguments;
* ``pow(x, 2)`` is ``x * x`` (GCC folds it so);
* the sensor-to-map transform is what tf2 computes for a sensor frame whose rotation was built by
  ``tf2::Quaternion::setRPY(0, 0, yaw)``.

Each reading is processed in its own costmap update cycle (one ``bufferIncomingRangeMsg`` followed
by one ``LayeredCostmap::updateMap``), as in Nav2's own tests.
"""

from __future__ import annotations

import math
import struct

import numpy as np

LETHAL = 254
FREE = 0
NO_INFORMATION = 255
DBL_MAX = float(np.finfo(np.float64).max)


def to_cost(p: float) -> int:
    """``static_cast<unsigned char>(p * 254)`` for ``p`` in [0, 1]."""
    return int(p * 254.0)


def to_prob(c: int) -> float:
    """``c / 254.0``."""
    return float(c) / 254.0


# ---------------------------------------------------------------- glibc tanh, written out

_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INVLN2 = 1.44269504088896338700e+00
_Q = (1.0, -3.33333333333331316428e-02, 1.58730158725481460165e-03,
      -7.93650757867487942473e-05, 4.00821782732936239552e-06, -2.01099218183624371326e-07)


def _high_word(x: float) -> int:
    return struct.unpack("<Q", struct.pack("<d", x))[0] >> 32


def expm1(x: float) -> float:
    """glibc's double ``expm1`` (fdlibm), every operation rounded separately; finite ``x`` only."""
    hx = _high_word(x)
    negative = bool(hx & 0x80000000)
    hx &= 0x7FFFFFFF
    if hx >= 0x4043687A and negative:  # x < -56 ln2
        return -1.0
    c = 0.0
    if hx > 0x3FD62E42:  # |x| > 0.5 ln2
        if hx < 0x3FF0A2B2:  # |x| < 1.5 ln2
            if not negative:
                hi, lo, k = x - _LN2_HI, _LN2_LO, 1
            else:
                hi, lo, k = x + _LN2_HI, -_LN2_LO, -1
        else:
            k = int(_INVLN2 * x + (-0.5 if negative else 0.5))
            t = float(k)
            hi = x - t * _LN2_HI
            lo = t * _LN2_LO
        x = hi - lo
        c = (hi - x) - lo
    elif hx < 0x3C900000:  # |x| < 2**-54
        return x
    else:
        k = 0
    hfx = 0.5 * x
    hxs = x * hfx
    r1_ = _Q[0] + hxs * _Q[1]
    h2 = hxs * hxs
    r2_ = _Q[2] + hxs * _Q[3]
    h4 = h2 * h2
    r3_ = _Q[4] + hxs * _Q[5]
    r1 = r1_ + h2 * r2_ + h4 * r3_
    t = 3.0 - r1 * hfx
    e = hxs * ((r1 - t) / (6.0 - x * t))
    if k == 0:
        return x - (x * e - hxs)
    e = x * (e - c) - c
    e -= hxs
    if k == -1:
        return 0.5 * (x - e) - 0.5
    if k == 1:
        if x < -0.25:
            return -2.0 * (e - (x + 0.5))
        return 1.0 + 2.0 * (x - e)
    if k <= -2 or k > 56:
        y = 1.0 - (e - x)
        return y * math.ldexp(1.0, k) - 1.0
    if k < 20:
        y = (1.0 - math.ldexp(1.0, -k)) - (e - x)
        return y * math.ldexp(1.0, k)
    y = x - (e + math.ldexp(1.0, -k))
    y += 1.0
    return y * math.ldexp(1.0, k)


def tanh(x: float) -> float:
    """glibc's double ``tanh`` (fdlibm) on :func:`expm1`; finite ``x`` only."""
    ix = _high_word(x) & 0x7FFFFFFF
    if x == 0.0:
        return x
    if ix >= 0x40360000:  # |x| >= 22
        z = 1.0
    elif ix < 0x3C800000:  # |x| < 2**-55
        return x * (1.0 + x)
    elif ix >= 0x3FF00000:  # |x| >= 1
        t = expm1(2.0 * abs(x))
        z = 1.0 - 2.0 / (t + 2.0)
    else:
        t = expm1(-2.0 * abs(x))
        z = -t / (t + 2.0)
    return z if x > 0.0 else -z


def normalize_angle(a: float) -> float:
    """``angles::normalize_angle`` (ROS 2 ``angles``): into (-pi, pi]."""
    r = math.fmod(a + math.pi, 2.0 * math.pi)
    if r <= 0.0:
        return r + math.pi
    return r - math.pi


# ---------------------------------------------------------------- the layer


class _Costmap:
    """The few ``Costmap2D`` coordinate helpers the layer uses (origin in m, cells ``[y][x]``)."""

    def __init__(self, origin, resolution, shape):
        self.ox, self.oy = float(origin[0]), float(origin[1])
        self.res = float(resolution)
        self.sy, self.sx = int(shape[0]), int(shape[1])

    def world_to_map(self, wx, wy):
        if wx < self.ox or wy < self.oy:
            return None
        mx, my = _int_cast((wx - self.ox) / self.res), _int_cast((wy - self.oy) / self.res)
        if 0 <= mx < self.sx and 0 <= my < self.sy:
            return mx, my
        return None

    def world_to_map_no_bounds(self, wx, wy):
        return _int_cast((wx - self.ox) / self.res), _int_cast((wy - self.oy) / self.res)

    def world_to_map_enforce_bounds(self, wx, wy):
        if wx < self.ox:
            mx = 0
        elif wx > self.res * self.sx + self.ox:
            mx = self.sx - 1
        else:
            mx = _int_cast((wx - self.ox) / self.res)
        if wy < self.oy:
            my = 0
        elif wy > self.res * self.sy + self.oy:
            my = self.sy - 1
        else:
            my = _int_cast((wy - self.oy) / self.res)
        return mx, my

    def map_to_world(self, mx, my):
        return self.ox + (mx + 0.5) * self.res, self.oy + (my + 0.5) * self.res


def _int_cast(v: float) -> int:
    """C++ ``(int)v`` (truncation), clipped to the int32 range where the C++ is undefined."""
    return int(max(-2.0**31, min(2.0**31 - 1, math.trunc(v))))


def _tf2_yaw_point(x, y, yaw, px):
    """Map-frame position of the sensor-frame point ``(px, 0, 0)``, as tf2 computes it."""
    s_, c_ = math.sin(yaw * 0.5), math.cos(yaw * 0.5)
    qx = qy = 0.0
    d = qx * qx + qy * qy + s_ * s_ + c_ * c_
    s = 2.0 / d
    zs = s_ * s
    m00 = 1.0 - (qy * (qy * s) + s_ * zs)
    m10 = qx * (qy * s) + c_ * zs
    return m00 * px + x, m10 * px + y


class Nav2RangeLayerReference:
    """The range layer's probability map plus the master (trinary) costmap, updated per reading.

    Args:
        origin: ``(2,)`` world position (m) of the corner of cell 0.
        resolution: cell size (m).
        shape: ``(H, W)`` cells.
        phi, inflate_cone, clear_threshold, mark_threshold, clear_on_max_reading,
        input_sensor_type: the Nav2 layer parameters of the same names.
        track_unknown_space: master default 255 (True) or 0 (False), as ``LayeredCostmap``.
    """

    def __init__(self, origin, resolution, shape, *, phi=1.2, inflate_cone=1.0,
                 clear_threshold=0.2, mark_threshold=0.8, clear_on_max_reading=False,
                 input_sensor_type="ALL", track_unknown_space=True):
        self.cm = _Costmap(origin, resolution, shape)
        self.phi_v = float(phi)
        self.inflate_cone = float(inflate_cone)
        self.clear_threshold = float(clear_threshold)
        self.mark_threshold = float(mark_threshold)
        self.clear_on_max_reading = bool(clear_on_max_reading)
        self.input_sensor_type = input_sensor_type
        self.prob = np.full((self.cm.sy, self.cm.sx), to_cost(0.5), np.uint8)
        self.default = NO_INFORMATION if track_unknown_space else FREE
        self.master = np.full((self.cm.sy, self.cm.sx), self.default, np.uint8)
        self.max_angle = 0.0

    # --- sensor model
    def gamma(self, theta):
        if abs(theta) > self.max_angle:
            return 0.0
        q = theta / self.max_angle
        return 1.0 - q * q

    def delta(self, phi):
        return 1.0 - (1.0 + tanh(2.0 * (phi - self.phi_v))) / 2.0

    def sensor_model(self, r, phi, theta):
        lbda = self.delta(phi) * self.gamma(theta)
        delta = self.cm.res
        if phi >= 0.0 and phi < r - 2.0 * delta * r:
            return (1.0 - lbda) * 0.5
        elif phi < r - delta * r:
            q = (phi - (r - 2.0 * delta * r)) / (delta * r)
            return lbda * 0.5 * (q * q) + (1.0 - lbda) * 0.5
        elif phi < r + delta * r:
            j = (r - phi) / (delta * r)
            return lbda * ((1.0 - 0.5 * (j * j)) - 0.5) + 0.5
        return 0.5

    # --- one message
    def process(self, pose, rng, min_range, max_range, field_of_view):
        """``bufferIncomingRangeMsg`` + ``updateMap`` for one reading (message fields float32)."""
        r = np.float32(rng)
        rmin, rmax, fov = np.float32(min_range), np.float32(max_range), np.float32(field_of_view)
        bounds = [DBL_MAX, DBL_MAX, -DBL_MAX, -DBL_MAX]  # min_x, min_y, max_x, max_y
        kind = self.input_sensor_type
        fixed = (rmin == rmax) if kind == "ALL" else (kind == "FIXED")
        run, clear = True, False
        if fixed:
            if not np.isinf(r):
                run = False
            else:
                if r > 0:
                    if not self.clear_on_max_reading:
                        run = False
                    clear = True
                r = rmin
        else:
            if r < rmin or r > rmax:
                run = False
            elif r >= rmax and self.clear_on_max_reading:
                clear = True
        if run:
            self.update_costmap(pose, r, fov, clear, bounds)
        self.update_map(bounds)

    def update_costmap(self, pose, r, fov, clear, bounds):
        cm = self.cm
        self.max_angle = float(fov / np.float32(2))
        r = float(r)
        x, y, yaw = (float(v) for v in pose)
        ox, oy = _tf2_yaw_point(x, y, yaw, 0.0)
        tx, ty = _tf2_yaw_point(x, y, yaw, r)
        dx, dy = tx - ox, ty - oy
        theta = math.atan2(dy, dx)
        d = math.sqrt(dx * dx + dy * dy)

        def touch(wx, wy):
            bounds[0] = min(wx, bounds[0])
            bounds[1] = min(wy, bounds[1])
            bounds[2] = max(wx, bounds[2])
            bounds[3] = max(wy, bounds[3])

        o_x, o_y = cm.world_to_map_no_bounds(ox, oy)
        bx0 = bx1 = o_x
        by0 = by1 = o_y
        touch(ox, oy)
        t_cell = cm.world_to_map(tx, ty)
        if t_cell is not None:
            self.prob[t_cell[1], t_cell[0]] = 233
            touch(tx, ty)
        mx = ox + math.cos(theta - self.max_angle) * d * 1.2
        my = oy + math.sin(theta - self.max_angle) * d * 1.2
        a_x, a_y = cm.world_to_map_no_bounds(mx, my)
        bx0, bx1, by0, by1 = min(bx0, a_x), max(bx1, a_x), min(by0, a_y), max(by1, a_y)
        touch(mx, my)
        mx = ox + math.cos(theta + self.max_angle) * d * 1.2
        my = oy + math.sin(theta + self.max_angle) * d * 1.2
        b_x, b_y = cm.world_to_map_no_bounds(mx, my)
        bx0, bx1, by0, by1 = min(bx0, b_x), max(bx1, b_x), min(by0, b_y), max(by1, b_y)
        touch(mx, my)
        bx0, by0 = max(0, bx0), max(0, by0)
        bx1, by1 = min(cm.sx, bx1), min(cm.sy, by1)
        if bx1 < 0 or by1 < 0:
            # the C++ casts bx1/by1 to unsigned here and loops (nearly) forever; we update nothing
            return
        area = np.float32(abs((a_x * (b_y - o_y) + b_x * (o_y - a_y) + o_x * (a_y - b_y)) / 2.0))
        bcciath = np.float32(-np.float32(self.inflate_cone) * area)
        for cx in range(bx0, bx1 + 1):
            for cy in range(by0, by1 + 1):
                if self.inflate_cone < 1.0:
                    w0 = (b_x - a_x) * (cy - a_y) - (b_y - a_y) * (cx - a_x)
                    w1 = (o_x - b_x) * (cy - b_y) - (o_y - b_y) * (cx - b_x)
                    w2 = (a_x - o_x) * (cy - o_y) - (a_y - o_y) * (cx - o_x)
                    if not (np.float32(w0) >= bcciath and np.float32(w1) >= bcciath
                            and np.float32(w2) >= bcciath):
                        continue
                wx, wy = cm.map_to_world(cx, cy)
                self.update_cell(ox, oy, theta, r, wx, wy, clear)

    def update_cell(self, ox, oy, ot, r, nx, ny, clear):
        cell = self.cm.world_to_map(nx, ny)
        if cell is None:
            return
        dx, dy = nx - ox, ny - oy
        theta = normalize_angle(math.atan2(dy, dx) - ot)
        phi = math.sqrt(dx * dx + dy * dy)
        sensor = 0.0 if clear else self.sensor_model(r, phi, theta)
        prior = to_prob(int(self.prob[cell[1], cell[0]]))
        prob_occ = sensor * prior
        prob_not = (1.0 - sensor) * (1.0 - prior)
        self.prob[cell[1], cell[0]] = to_cost(prob_occ / (prob_occ + prob_not))

    # --- LayeredCostmap::updateMap with this layer alone
    def update_map(self, bounds):
        cm = self.cm
        x0, y0 = cm.world_to_map_enforce_bounds(bounds[0], bounds[1])
        xn, yn = cm.world_to_map_enforce_bounds(bounds[2], bounds[3])
        x0, y0 = max(0, x0), max(0, y0)
        xn, yn = min(cm.sx, xn + 1), min(cm.sy, yn + 1)
        if xn < x0 or yn < y0:
            return
        clear, mark = to_cost(self.clear_threshold), to_cost(self.mark_threshold)
        for j in range(y0, yn):
            for i in range(x0, xn):
                self.master[j, i] = self.default  # resetMap
                prob = int(self.prob[j, i])
                if prob == NO_INFORMATION:
                    continue
                elif prob > mark:
                    current = LETHAL
                elif prob < clear:
                    current = FREE
                else:
                    continue
                old = int(self.master[j, i])
                if old == NO_INFORMATION or old < current:
                    self.master[j, i] = current


def nav2_range_costmap_reference(poses, ranges, min_ranges, max_ranges, fields_of_view,
                                 origin, resolution, shape, **params):
    """Run :class:`Nav2RangeLayerReference` over readings, one update cycle per reading.

    Args:
        poses: ``(N, 3)`` sensor poses ``(x m, y m, yaw rad)`` in the map frame.
        ranges, min_ranges, max_ranges: ``(N,)`` ``sensor_msgs/Range`` fields (m).
        fields_of_view: ``(N,)`` full cone angle (rad).
        origin, resolution, shape: the grid (m, m, ``(H, W)`` cells).
        **params: keyword parameters of :class:`Nav2RangeLayerReference`.

    Returns:
        ``(master, prob)``: ``(H, W)`` uint8 master costmap and range-layer probability costs.
    """
    layer = Nav2RangeLayerReference(origin, resolution, shape, **params)
    n = np.shape(poses)[0]
    for i in range(n):
        layer.process(np.asarray(poses)[i], np.asarray(ranges)[i], np.asarray(min_ranges)[i],
                      np.asarray(max_ranges)[i], np.asarray(fields_of_view)[i])
    return layer.master.copy(), layer.prob.copy()


__all__ = ["Nav2RangeLayerReference", "nav2_range_costmap_reference", "tanh", "expm1",
           "normalize_angle", "to_cost", "to_prob"]
