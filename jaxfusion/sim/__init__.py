"""Simulators that produce sensor logs for the mapping pipeline.

* :mod:`jaxfusion.sim.indoor`: an indoor 2.5D world of walls, boxes and glass panes, a depth
  camera like the ASUS Xtion Pro Live, an array of Devantech SRF08 ultrasound sensors, and a
  robot driven along waypoints (after Forouher et al., sections III-V).
* :mod:`jaxfusion.sim.scenarios`: the named, seeded configurations of that paper
  (``scenario1``-``scenario3``, and the failure cases ``rotated_pane``, ``side_approach`` and
  ``wall_protrusions``) and
  :func:`~jaxfusion.sim.scenarios.run_scenario`.
"""
