"""The named, seeded scenarios of Forouher et al. (sections IV and V), built on :mod:`.indoor`.

Every scenario is a room with 2 m high walls, the robot of Fig. 5 (seven SRF08 sensors facing
-15 ... 75 deg, two Xtion cameras facing 0 and 52 deg, see :mod:`.indoor`) driven at 0.3 m/s,
and named objects for the metrics.  Painted walls are smooth for ultrasound
(:data:`WALL_MAX_INCIDENCE`, 60 deg), panes specular past 50 deg, boxes, stands and protrusions
diffuse.  Map frame in metres; headings in radians counter-clockwise from +x.

``scenario1`` (IV-A, Figs. 7-8)
    Room 6 x 4 m.  A 2.0 m wide, 1.0 m tall acrylic ``pane`` across the robot's path, from
    (3.0, 1.0) to (3.0, 3.0), with a 0.3 x 0.1 m, 1.0 m tall stand at each end
    (``stand_right`` at y 0.9-1.0, ``stand_left`` at y 3.0-3.1) and a 0.5 x 0.5 x 0.6 m
    ``box`` behind it centred at (3.8, 2.2).  Route: (0.5, 2.4) east to (2.0, 2.4), turn
    right, south to (2.0, 0.9) (the pane on the robot's left, where the sensors point).
``scenario2`` (IV-B, Fig. 9)
    Room 6 x 4 m.  A 1.0 m long, 0.5 m tall ``pane`` at right angles to the bottom ``wall``
    (y = 0) with no gap, from (3.0, 0.0) to (3.0, 1.0).  Route: (1.0, 2.6) east past the
    pane's free end to (4.6, 2.6), turn right, south to (4.6, 0.5), turn right and west along
    the wall to (3.8, 0.5), facing the pane 0.8 m ahead with the wall on the left, where the
    front-left sensors point, and wait 2 s.  This is the layout Fig. 10 describes (the wall at
    the bottom, the pane on the left, the front-left sensors updating the map in front of
    the robot).  The other approach, at right angles to the wall beside the pane, is the
    failure case ``side_approach``.
``scenario3`` (IV-C, Fig. 10)
    ``scenario2`` with the cameras blinded (frames with no returns).
``rotated_pane`` (V)
    ``scenario1``'s pane and stands rotated 70 deg clockwise about the pane's centre (3.0, 2.0),
    past the 50 deg threshold; the robot drives straight at it from (0.3, 2.0) to (1.4, 2.0)
    and waits 3 s.  Every ray that meets the pane meets it past the threshold, so the pane
    never echoes: the sensors report the farther stands, box and walls
    (``specular="lost"``) or a longer mirrored path (``"multipath"``).
``side_approach`` (V, found here, not in the paper)
    ``scenario2``'s room and pane, the robot driving (1.0, 2.6) east to (2.3, 2.6), turning
    right and south to (2.3, 1.1), facing the wall with the pane to the front-left, and
    waiting 2 s.  While it turns at (2.3, 2.6) its cones meet the pane at about 74 deg, past
    the threshold, and echo off the wall beyond, so they clear the pane's foot (the 0.2 m
    next to the wall).  Every later echo that covers the foot is at the range of the
    camera-seen wall, so the gate files it as case A and drops its marking: the fused map
    misses the foot (pane detection 0.86) while the ultrasound-only map has it.
``wall_protrusions`` (V)
    A corridor 6 x 3 m: the left ``wall`` at y = 1.2 with three 0.2 x 0.15 m, 1.0 m tall
    protrusions (``protrusion_1`` ... ``_3`` at x = 1.5, 2.7, 3.9, against the wall); the robot
    drives east along y = 0.75, 0.2 m from its side to the wall, from x = 0.4 to 5.0.  The
    protrusions' faces meet the outer rays of the forward cones head-on, so they read as
    obstacles in front of the robot.

``room`` is the rest of each room's walls.  :func:`run_scenario` returns the :class:`SimLog`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from jaxfusion.core.grid import Grid, make_grid
from jaxfusion.sim import indoor as I

SCENARIO_NAMES = ("scenario1", "scenario2", "scenario3", "rotated_pane", "side_approach",
                  "wall_protrusions")

#: specular threshold of painted walls for ultrasound (rad)
WALL_MAX_INCIDENCE = math.radians(60.0)
#: rotation of the pane in ``rotated_pane`` (rad, clockwise)
PANE_ROTATION = math.radians(70.0)


@dataclass(frozen=True, eq=False)
class Scenario:
    """A named configuration.

    Attributes:
        name, description: identification.
        world: the :class:`~.indoor.World` (objects named for the metrics).
        route: the robot's :class:`~.indoor.Route`.
        ultrasound: the :class:`~.indoor.UltrasoundArray`.
        camera: the :class:`~.indoor.DepthCamera`.
        duration: seconds simulated (the route's duration).
        pane: name of the pane object (for the apparent-width metric), or None.
        objects: names of the objects the metrics report.
        grid_origin: ``(2,)`` suggested map origin (m, corner of cell 0).
        grid_extent: ``(width, height)`` suggested map size (m) covering the room.
    """

    name: str
    description: str
    world: I.World
    route: I.Route
    ultrasound: I.UltrasoundArray
    camera: I.DepthCamera
    duration: float
    pane: str | None
    objects: tuple[str, ...]
    grid_origin: tuple[float, float]
    grid_extent: tuple[float, float]

    def grid(self, resolution: float = 0.03) -> Grid:
        """A 2D grid covering the room with a margin (default 0.03 m cells, as the paper)."""
        w = int(math.ceil(self.grid_extent[0] / resolution - 1e-9))
        h = int(math.ceil(self.grid_extent[1] / resolution - 1e-9))
        return make_grid(self.grid_origin, resolution, (h, w))


def _room(w: float, h: float, y0: float = 0.0, height: float = 2.0):
    """The bottom ``wall`` (y = y0) and the other three sides as ``room``."""
    return [I.wall("wall", [(0.0, y0), (w, y0)], height=height, max_incidence=WALL_MAX_INCIDENCE),
            I.wall("room", [(w, y0), (w, y0 + h), (0.0, y0 + h), (0.0, y0)], height=height,
                   max_incidence=WALL_MAX_INCIDENCE)]


def _rotate(points, centre, angle):
    c, s = math.cos(angle), math.sin(angle)
    p = np.asarray(points, np.float64) - centre
    return p @ np.array([[c, -s], [s, c]]).T + centre


def _pane_objects(rotation: float = 0.0):
    centre = np.array([3.0, 2.0])
    a, b = _rotate([(3.0, 1.0), (3.0, 3.0)], centre, rotation)
    objs = [I.pane("pane", a, b, z_min=0.0, z_max=1.0)]
    for name, cy in (("stand_right", 0.95), ("stand_left", 3.05)):
        st = I.box(name, (3.0, cy), (0.3, 0.1), z_max=1.0)
        objs.append(I.make_object(name, _rotate(st.vertices, centre, rotation), closed=True,
                                  filled=True, z_max=1.0))
    return objs


def _build(name: str) -> Scenario:
    us = I.ultrasound_array()
    cam = I.depth_camera()
    if name == "scenario1":
        objs = _room(6.0, 4.0) + _pane_objects() + [I.box("box", (3.8, 2.2), (0.5, 0.5), z_max=0.6)]
        route = I.make_route([(0.5, 2.4), (2.0, 2.4), (2.0, 0.9)])
        desc = "2.0 x 1.0 m acrylic pane across the path, a stand at each end, a box behind it"
        pane_name, origin, extent = "pane", (-0.2, -0.2), (6.4, 4.4)
    elif name in ("scenario2", "scenario3", "side_approach"):
        objs = _room(6.0, 4.0) + [I.pane("pane", (3.0, 0.0), (3.0, 1.0), z_min=0.0, z_max=0.5)]
        desc = "1.0 x 0.5 m acrylic pane at right angles to a wall, no gap"
        if name == "side_approach":
            route = I.make_route([(1.0, 2.6), (2.3, 2.6), (2.3, 1.1)], dwell=2.0)
            desc += ", approached at right angles to the wall beside the pane"
        else:
            route = I.make_route([(1.0, 2.6), (4.6, 2.6), (4.6, 0.5), (3.8, 0.5)], dwell=2.0)
        if name == "scenario3":
            cam = dataclasses.replace(cam, blinded=True)
            desc += "; the depth cameras blinded"
        pane_name, origin, extent = "pane", (-0.2, -0.2), (6.4, 4.4)
    elif name == "rotated_pane":
        objs = (_room(6.0, 4.0) + _pane_objects(-PANE_ROTATION)
                + [I.box("box", (3.8, 2.2), (0.5, 0.5), z_max=0.6)])
        route = I.make_route([(0.3, 2.0), (1.4, 2.0)], dwell=3.0)
        desc = "scenario 1's pane rotated 70 deg, past the 50 deg specular threshold"
        pane_name, origin, extent = "pane", (-0.2, -0.2), (6.4, 4.4)
    elif name == "wall_protrusions":
        objs = [I.wall("wall", [(0.0, 1.2), (6.0, 1.2)], max_incidence=WALL_MAX_INCIDENCE),
                I.wall("room", [(6.0, 1.2), (6.0, -1.8), (0.0, -1.8), (0.0, 1.2)],
                       max_incidence=WALL_MAX_INCIDENCE)]
        objs += [I.box(f"protrusion_{i + 1}", (x, 1.125), (0.2, 0.15), z_max=1.0)
                 for i, x in enumerate((1.5, 2.7, 3.9))]
        route = I.make_route([(0.4, 0.75), (5.0, 0.75)])
        desc = "driving 0.2 m from a wall with protrusions"
        pane_name, origin, extent = None, (-0.2, -2.0), (6.4, 3.4)
    else:
        raise ValueError(f"name must be one of {SCENARIO_NAMES}, got {name!r}")
    world = I.make_world(objs)
    return Scenario(name=name, description=desc, world=world, route=route, ultrasound=us,
                    camera=cam, duration=route.duration, pane=pane_name, objects=world.names,
                    grid_origin=origin, grid_extent=extent)


def get_scenario(name: str, *, specular: str | None = None) -> Scenario:
    """The :class:`Scenario` called ``name`` (one of :data:`SCENARIO_NAMES`).

    Args:
        name: scenario name.
        specular: override the ultrasound specular mode (``"lost"`` or ``"multipath"``).

    Raises:
        ValueError: for an unknown name or specular mode.
    """
    if name not in SCENARIO_NAMES:
        raise ValueError(f"name must be one of {SCENARIO_NAMES}, got {name!r}")
    sc = _build(name)
    if specular is not None:
        if specular not in I.SPECULAR_MODES:
            raise ValueError(f"specular must be one of {I.SPECULAR_MODES}, got {specular!r}")
        sc = dataclasses.replace(sc, ultrasound=dataclasses.replace(sc.ultrasound,
                                                                    specular=specular))
    return sc


def run_scenario(name: str, seed: int = 0, *, pose_noise=(0.0, 0.0), specular: str | None = None,
                 duration: float | None = None) -> I.SimLog:
    """Simulate the scenario ``name`` with ``seed``.

    Args:
        name: one of :data:`SCENARIO_NAMES`.
        seed: seeds every noise source (non-negative int); equal seeds give equal logs.
        pose_noise: ``(sigma_xy, sigma_yaw)`` of the reported poses (m, rad); exact by default.
        specular: override the ultrasound specular mode.
        duration: seconds to simulate (default: the whole route).

    Returns:
        The :class:`~.indoor.SimLog`.

    Raises:
        ValueError: for an unknown name, a bad seed, duration, pose noise or specular mode.
    """
    sc = get_scenario(name, specular=specular)
    return I.simulate(sc.world, sc.route, sc.ultrasound, sc.camera,
                      duration=sc.duration if duration is None else duration, seed=seed,
                      pose_noise=pose_noise, name=name)


__all__ = ["SCENARIO_NAMES", "WALL_MAX_INCIDENCE", "PANE_ROTATION", "Scenario", "get_scenario",
           "run_scenario"]
