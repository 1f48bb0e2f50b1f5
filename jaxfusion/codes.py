"""Every integer code jaxfusion stores or reports, in one place.

Each family is an :class:`enum.IntEnum` (for users: names, iteration, ``GateCase(2).name``), and
its members are also bound to plain module-level ints (``HIT``, ``GATE_A``, ``LETHAL``, ...) that
the kernels use inside ``jit``, where a Python ``int`` stays a weakly typed constant.

* :class:`ReadingKind`: how a range reading is used, by the rules of ROS REP-117.
* :class:`GateCase`: the plausibility gate of Forouher et al. (section III-C): A the camera
  explains the echo, B the camera saw free space where the echo is, C the camera saw nothing.
* :class:`Cost`: costmap_2d / ``nav_msgs/OccupancyGrid`` codes of a 2D layer.
* :class:`Voxel`: a voxel's state, as ``voxel_grid::VoxelStatus``.
* :class:`CellRole`: what a beam does to a cell of its cone window.
"""

from __future__ import annotations

from enum import IntEnum


class ReadingKind(IntEnum):
    """How a range reading is used (REP-117)."""

    HIT = 0  #: an echo inside ``[min_range, max_range)``: clear up to it, mark at it
    NO_ECHO = 1  #: ``+inf`` or ``max_range``: clear the whole cone
    TOO_CLOSE = 2  #: ``-inf``: an object nearer than ``min_range``, marked there
    IGNORED = 3  #: NaN or out of range: counted, never used


class GateCase(IntEnum):
    """The A/B/C plausibility gate of Forouher et al. for one ultrasound beam."""

    NONE = 0  #: the beam marks nothing (no echo, or ignored)
    A = 1  #: the camera sees an obstacle at the echo: the camera layer has it
    B = 2  #: a camera obstacle in front of the echo (its clearing area): implausible, not marked
    C = 3  #: no camera obstacle in the marking or clearing area (glass, out of view): the ultrasound marks


class Cost(IntEnum):
    """costmap_2d cell codes (``FREE_SPACE``, ``LETHAL_OBSTACLE``, ``NO_INFORMATION``)."""

    FREE = 0
    LETHAL = 254
    NO_INFORMATION = 255


class Voxel(IntEnum):
    """A voxel's state, as ``voxel_grid::VoxelStatus``."""

    FREE = 0
    UNKNOWN = 1
    MARKED = 2


class CellRole(IntEnum):
    """What a beam does to one cell of its cone window."""

    IRRELEVANT = 0  #: outside the cone, or beyond the echo
    CLEARING = 1  #: inside the cone, short of the echo
    MARKING = 2  #: inside the cone, on the echo's arc


HIT, NO_ECHO, TOO_CLOSE, IGNORED = (int(k) for k in ReadingKind)
KIND_NAMES = tuple(k.name.lower() for k in ReadingKind)

GATE_NONE, GATE_A, GATE_B, GATE_C = (int(k) for k in GateCase)
GATE_NAMES = ("none", "A", "B", "C")

FREE_COST, LETHAL, NO_INFORMATION = int(Cost.FREE), int(Cost.LETHAL), int(Cost.NO_INFORMATION)

VOXEL_FREE, VOXEL_UNKNOWN, VOXEL_MARKED = (int(k) for k in Voxel)

IRRELEVANT, CLEARING, MARKING = (int(k) for k in CellRole)

__all__ = ["ReadingKind", "GateCase", "Cost", "Voxel", "CellRole", "HIT", "NO_ECHO", "TOO_CLOSE", "IGNORED",
           "KIND_NAMES", "GATE_NONE", "GATE_A", "GATE_B", "GATE_C", "GATE_NAMES", "FREE_COST", "LETHAL",
           "NO_INFORMATION", "VOXEL_FREE", "VOXEL_UNKNOWN", "VOXEL_MARKED", "IRRELEVANT", "CLEARING", "MARKING"]
