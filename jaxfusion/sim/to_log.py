"""Write a simulated run (:class:`jaxfusion.sim.indoor.SimLog`) as a jaxfusion log on disk."""

from __future__ import annotations

import numpy as np

from jaxfusion.io.log import LogWriter


def write_simlog(log, path, *, true_poses: bool = False) -> None:
    """Write ``log`` to the log directory ``path`` (mounting poses, ranges, robot poses, clouds).

    Range readings are stored per sensor with the sensor's mounting pose; the replay puts
    them back in the map frame with the (interpolated) robot pose.
    """
    us = log.ultrasound
    pose = log.pose_true if true_poses else log.pose
    with LogWriter(path, metadata={"source": "jaxfusion.sim.indoor", "scenario": log.name, "seed": int(log.seed)}) as w:
        for i, (x, y, yaw) in enumerate(np.asarray(us.mounts, np.float64)):
            w.add_sensor(f"us{i}", "ultrasound", x=float(x), y=float(y), z=float(us.z), yaw=float(yaw))
        if log.camera is not None:
            for i, (x, y, z, yaw, pitch) in enumerate(np.asarray(log.camera.mounts, np.float64)):
                w.add_sensor(f"cam{i}", "camera", x=float(x), y=float(y), z=float(z), yaw=float(yaw), pitch=float(pitch))
        w.write_poses(log.pose_time, pose[:, 0], pose[:, 1], pose[:, 2])
        ids = np.array([f"us{int(s)}" for s in log.us_sensor], dtype=object)
        w.write_ranges(log.us_time, ids, log.us_range, min_range=us.min_range, max_range=us.max_range, fov=us.fov)
        for f in range(len(log.cam_time)):
            pts = log.cam_points[f][log.cam_mask[f]]
            w.write_cloud(float(log.cam_time[f]), f"cam{int(log.cam_camera[f])}", pts)


__all__ = ["write_simlog"]
