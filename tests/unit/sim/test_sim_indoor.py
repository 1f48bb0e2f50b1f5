"""Tests of the indoor simulator (jaxfusion.sim.indoor) and its scenarios (jaxfusion.sim.scenarios)."""

import math

import numpy as np
import pytest

from jaxfusion import Beams
from jaxfusion.frames import pose_matrix
from jaxfusion.sim import indoor as I
from jaxfusion.sim import scenarios as S

SMALL_CAM = dict(stride=16, frame_every=15)  # 40 x 30 rays, 2 Hz: fast


def _one_sensor(**kw):
    kw.setdefault("range_noise", 0.0)
    return I.ultrasound_array([[0.0, 0.0, 0.0]], **kw)


def _to_map(points, pose):
    t = np.asarray(pose_matrix(*[float(v) for v in pose]), np.float64)
    return points.astype(np.float64) @ t[:3, :3].T + t[:3, 3]


def _pane_and_box_world():
    return I.make_world([I.pane("pane", (2.0, -1.0), (2.0, 1.0)),
                         I.box("box", (3.0, 0.0), (0.4, 0.4), z_max=1.5)])


# ------------------------------------------------------------------------------ cast_rays


def _cast_reference(world, o, d):
    """Slow loop over rays and segments."""
    out = np.full(len(o), np.inf)
    for i in range(len(o)):
        for a, b in zip(world.seg_a, world.seg_b):
            e = b - a
            den = d[i, 0] * e[1] - d[i, 1] * e[0]
            if abs(den) < 1e-12:
                continue
            w = a - o[i]
            t = (w[0] * e[1] - w[1] * e[0]) / den
            s = (w[0] * d[i, 1] - w[1] * d[i, 0]) / den
            if t > 1e-7 and 0 <= s <= 1:
                out[i] = min(out[i], t)
    return out


def test_cast_rays_matches_a_loop_reference():
    world = S.get_scenario("scenario1").world
    rng = np.random.default_rng(0)
    o = rng.uniform([0.2, 0.2], [5.8, 3.8], (200, 2))
    ang = rng.uniform(-np.pi, np.pi, 200)
    d = np.stack([np.cos(ang), np.sin(ang)], -1)
    t, seg = I.cast_rays(world, o, d)
    np.testing.assert_allclose(t, _cast_reference(world, o, d), rtol=1e-12)
    assert np.all(seg >= 0)  # a closed room: every ray meets a wall


# ------------------------------------------------------------------------------ depth camera


def test_camera_never_sees_glass_but_sees_the_box_behind_it():
    world = _pane_and_box_world()
    cam = I.depth_camera([[0, 0, 0.6, 0, 0]], noise=0.0, stride=8)
    pose = np.array([0.5, 0.0, 0.6, 0.0, 0.0])
    pts, mask = I.render_frame(world, cam, pose)
    q = _to_map(pts[mask], pose)
    assert mask.sum() > 100
    assert not np.any(np.abs(q[:, 0] - 2.0) < 0.05)  # nothing on the pane
    on_box_face = np.abs(q[:, 0] - 2.8) < 1e-6
    assert on_box_face.sum() > 50
    assert np.all(np.abs(q[on_box_face, 1]) <= 0.2 + 1e-9)


def test_camera_sees_the_pane_when_it_is_opaque():
    world = I.make_world([I.make_object("pane", [(2.0, -1.0), (2.0, 1.0)], z_max=1.0)])
    cam = I.depth_camera([[0, 0, 0.6, 0, 0]], noise=0.0, stride=8)
    pts, mask = I.render_frame(world, cam, np.array([0.5, 0.0, 0.6, 0.0, 0.0]))
    q = _to_map(pts[mask], np.array([0.5, 0.0, 0.6, 0.0, 0.0]))
    np.testing.assert_allclose(q[:, 0], 2.0, atol=1e-6)
    assert q[:, 2].min() >= -1e-9 and q[:, 2].max() <= 1.0 + 1e-9  # within the object's heights


def test_camera_returns_only_within_its_useful_range():
    cam = I.depth_camera([[0, 0, 0.6, 0, 0]], noise=0.0, stride=16)
    for x, want in ((0.5, False), (2.0, True), (3.4, True), (3.6, False)):
        world = I.make_world([I.wall("w", [(x, -5.0), (x, 5.0)])])
        pts, mask = I.render_frame(world, cam, np.zeros(5) + np.array([0, 0, 0.6, 0, 0]))
        depth = pts[mask, 0]
        assert bool(np.any((depth > 0.8) & (depth <= 3.5))) == want
        assert np.all((depth >= 0.8) & (depth <= 3.5))


def test_camera_excludes_the_floor_unless_asked():
    world = I.make_world([I.wall("w", [(3.0, -5.0), (3.0, 5.0)])])
    pose = np.array([0.0, 0.0, 0.6, 0.0, 0.3])  # pitched down: the lower rays meet the floor
    for see_floor in (False, True):
        cam = I.depth_camera([[0, 0, 0.6, 0, 0.3]], noise=0.0, stride=16, see_floor=see_floor)
        pts, mask = I.render_frame(world, cam, pose)
        q = _to_map(pts[mask], pose)
        on_floor = np.abs(q[:, 2]) < 1e-6
        assert bool(on_floor.any()) == see_floor
        assert np.allclose(q[~on_floor, 0], 3.0)


def test_depth_noise_grows_with_the_square_of_range():
    cam = I.depth_camera([[0, 0, 0.6, 0, 0]], noise=1.2e-3, stride=8)
    sd = []
    for x in (1.0, 3.0):
        world = I.make_world([I.wall("w", [(x, -5.0), (x, 5.0)])])
        pts, mask = I.render_frame(world, cam, np.array([0, 0, 0.6, 0, 0]), np.random.default_rng(1))
        sd.append(np.std(pts[mask, 0] - x))
        np.testing.assert_allclose(sd[-1], 1.2e-3 * x * x, rtol=0.1)
    assert 7.0 < sd[1] / sd[0] < 11.0


def test_sunlight_blinding_gives_no_points():
    cam = I.depth_camera([[0, 0, 0.6, 0, 0]], blinded=True, stride=16)
    pts, mask = I.render_frame(_pane_and_box_world(), cam, np.array([0.5, 0, 0.6, 0, 0]))
    assert pts.shape == (cam.n_points, 3) and not mask.any() and not pts.any()
    log = S.run_scenario("scenario3", 0, duration=2.0)
    assert log.cam_mask.shape[0] > 0 and not log.cam_mask.any()


def test_camera_rays_cover_the_xtion_field_of_view():
    cam = I.depth_camera()
    r = cam.rays()
    assert r.shape == (160 * 120, 3) and cam.n_points == 19200
    h = np.degrees(np.arctan(r[:, 1]))
    v = np.degrees(np.arctan(r[:, 2]))
    assert 28.0 < h.max() < 29.0 and np.isclose(h.min(), -h.max())
    assert 22.0 < v.max() < 22.5 and np.isclose(v.min(), -v.max())
    assert r[0, 1] > 0 and r[0, 2] > 0  # first pixel is top-left: left (+y) and up (+z)


# ------------------------------------------------------------------------------ ultrasound


def test_ultrasound_sees_glass_head_on():
    world = _pane_and_box_world()
    r, true_r, obj = I.ultrasound_ranges(world, _one_sensor(), np.array([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(true_r, [1.0], atol=1e-9)
    assert obj[0] == world.index("pane") and r[0] == np.float32(1.0)


def test_ultrasound_first_echo_is_the_nearest_surface_inside_the_cone():
    # a near post off-axis but inside the 35 deg cone, a far wall straight ahead
    world = I.make_world([I.wall("far", [(2.0, -3.0), (2.0, 3.0)]),
                          I.box("post", (1.0, 0.25), (0.05, 0.05))])
    r, _, obj = I.ultrasound_ranges(world, _one_sensor(), np.array([[0.0, 0.0, 0.0]]))
    assert world.objects[obj[0]].name == "post" and 0.95 < r[0] < 1.05
    narrow = _one_sensor(fov=math.radians(10.0))  # the post is now outside the cone
    r, _, obj = I.ultrasound_ranges(world, narrow, np.array([[0.0, 0.0, 0.0]]))
    assert world.objects[obj[0]].name == "far" and np.isclose(r[0], 2.0)


def test_ultrasound_echo_is_lost_past_the_incidence_threshold():
    centre = np.array([1.5, 0.0])
    sensor = _one_sensor(fov=math.radians(30.0))
    for tilt_deg, lost in ((0.0, False), (30.0, False), (70.0, True), (80.0, True)):
        # a pane whose normal makes tilt_deg with the sensor axis (+x)
        t = math.radians(tilt_deg)
        u = np.array([math.sin(t), math.cos(t)])
        world = I.make_world([I.pane("pane", centre - u, centre + u)])
        r, true_r, obj = I.ultrasound_ranges(world, sensor, np.array([[0.0, 0.0, 0.0]]))
        assert bool(np.isposinf(r[0])) == lost and bool(np.isinf(true_r[0])) == lost
        assert (obj[0] == -1) == lost


def test_lost_echo_lets_a_farther_surface_answer_and_multipath_reads_long():
    # the ray along +x meets a pane at 60 deg incidence at (1, 0); the mirror image of the ray
    # leaves at +60 deg and meets a wall perpendicular to it 0.5 m further on
    p = np.array([1.0, 0.0])
    u = np.array([math.cos(math.radians(30.0)), math.sin(math.radians(30.0))])
    d2 = np.array([math.cos(math.radians(60.0)), math.sin(math.radians(60.0))])
    q = p + 0.5 * d2
    n2 = np.array([-d2[1], d2[0]])
    objs = [I.pane("pane", p - 0.5 * u, p + 0.5 * u), I.wall("wall", [q - 0.3 * n2, q + 0.3 * n2])]
    world = I.make_world(objs)
    pose = np.array([[0.0, 0.0, 0.0]])
    lost = _one_sensor(n_rays=1, fov=0.1)
    assert np.isposinf(I.ultrasound_ranges(world, lost, pose)[0][0])
    multi = _one_sensor(n_rays=1, fov=0.1, specular="multipath")
    r, true_r, obj = I.ultrasound_ranges(world, multi, pose)
    np.testing.assert_allclose(true_r, [1.5], atol=1e-5)
    assert world.objects[obj[0]].name == "wall"


def test_ultrasound_reading_rules_too_close_and_out_of_range():
    world = I.make_world([I.wall("w", [(0.02, -1.0), (0.02, 1.0)])])
    r, _, _ = I.ultrasound_ranges(world, _one_sensor(), np.array([[0.0, 0.0, 0.0]]))
    assert np.isneginf(r[0])
    world = I.make_world([I.wall("w", [(4.0, -5.0), (4.0, 5.0)])])
    r, true_r, obj = I.ultrasound_ranges(world, _one_sensor(), np.array([[0.0, 0.0, 0.0]]))
    assert np.isposinf(r[0]) and np.isclose(true_r[0], 4.0) and obj[0] == -1


def test_ultrasound_ignores_objects_outside_its_vertical_cone():
    low = I.make_world([I.box("kerb", (1.0, 0.0), (0.1, 2.0), z_max=0.02)])
    r, _, _ = I.ultrasound_ranges(low, _one_sensor(z=1.0, fov=math.radians(20.0)),
                                  np.array([[0.0, 0.0, 0.0]]))
    assert np.isposinf(r[0])


def test_ultrasound_range_noise_is_gaussian_with_the_given_sigma():
    world = I.make_world([I.wall("w", [(1.0, -5.0), (1.0, 5.0)])])
    us = I.ultrasound_array([[0, 0, 0]], range_noise=0.02, n_rays=1)
    r, _, _ = I.ultrasound_ranges(world, us, np.zeros((4000, 3)), np.random.default_rng(0))
    assert abs(np.mean(r) - 1.0) < 2e-3 and abs(np.std(r) - 0.02) < 2e-3


# ------------------------------------------------------------------------------ robot and log


def test_route_turns_on_the_spot_then_drives_at_its_speed():
    route = I.make_route([(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)], speed=0.5, turn_rate=1.0, dwell=1.0)
    assert np.isclose(route.duration, 2.0 + math.pi / 2 + 2.0 + 1.0)
    p = route.pose_at([0.0, 1.0, 2.0, 2.0 + math.pi / 4, 2.0 + math.pi / 2 + 1.0, 100.0])
    np.testing.assert_allclose(p[:, :2], [[0, 0], [0.5, 0], [1, 0], [1, 0], [1, 0.5], [1, 1]],
                               atol=1e-12)
    np.testing.assert_allclose(p[:, 2], [0, 0, 0, math.pi / 4, math.pi / 2, math.pi / 2],
                               atol=1e-12)


def test_sensors_fire_sequentially_at_8_hz_each():
    log = S.run_scenario("scenario2", 0, duration=3.0)
    n = log.ultrasound.n
    assert n == 7
    np.testing.assert_allclose(np.diff(log.us_time), 1.0 / (8.0 * n), rtol=1e-9)
    assert np.array_equal(log.us_sensor, np.arange(len(log.us_time)) % n)
    for k in range(n):
        t = log.us_time[log.us_sensor == k]
        np.testing.assert_allclose(np.diff(t), 0.125, rtol=1e-9)
    assert len(np.unique(log.us_time)) == len(log.us_time)  # one sensor at a time


def test_seeded_runs_are_deterministic():
    a = S.run_scenario("scenario1", 3, duration=2.0, pose_noise=(0.02, 0.01))
    b = S.run_scenario("scenario1", 3, duration=2.0, pose_noise=(0.02, 0.01))
    c = S.run_scenario("scenario1", 4, duration=2.0, pose_noise=(0.02, 0.01))
    for f in ("us_range", "us_pose", "cam_points", "cam_mask", "cam_pose", "pose"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert not np.array_equal(a.us_range, c.us_range)
    assert not np.array_equal(a.cam_points, c.cam_points)
    np.testing.assert_array_equal(a.pose_true, c.pose_true)


def test_pose_noise_changes_reported_poses_not_sensing():
    exact = S.run_scenario("scenario2", 0, duration=2.0)
    noisy = S.run_scenario("scenario2", 0, duration=2.0, pose_noise=(0.03, 0.02))
    np.testing.assert_array_equal(exact.pose, exact.pose_true)
    np.testing.assert_array_equal(exact.pose_true, noisy.pose_true)
    np.testing.assert_array_equal(exact.us_range, noisy.us_range)
    err = noisy.pose[:, :2] - noisy.pose_true[:, :2]
    assert 0.001 < np.sqrt(np.mean(err**2)) < 0.1
    assert not np.array_equal(noisy.us_pose, noisy.us_pose_true)


def test_log_poses_place_sensors_on_the_robot():
    log = S.run_scenario("scenario1", 0, duration=1.0)
    rob = log.route.pose_at(log.us_time)
    want = I.sensor_poses(rob, log.ultrasound.mounts[log.us_sensor])
    np.testing.assert_allclose(log.us_pose, want, atol=1e-6)
    cam = log.camera
    for i in range(len(log.cam_time)):
        want = I.camera_poses(log.route.pose_at(log.cam_time[i]), cam.mounts[log.cam_camera[i]])
        np.testing.assert_allclose(log.cam_pose[i], want[0], atol=1e-6)
    np.testing.assert_allclose(log.cam_frame / 30.0, log.cam_time)
    assert np.all(log.cam_frame % cam.frame_every == 0)


def test_log_gives_beams_and_time_ordered_events():
    log = S.run_scenario("scenario1", 0, duration=1.0)
    b = log.beams()
    assert isinstance(b, Beams) and b.n == len(log.us_time)
    np.testing.assert_allclose(np.asarray(b.fov), log.ultrasound.fov, rtol=1e-6)
    assert log.beams(slice(0, 5)).n == 5
    ev = log.events()
    assert len(ev) == len(log.us_time) + len(log.cam_time)
    assert [e[0] for e in ev] == sorted(e[0] for e in ev)
    assert ev[0][1] == "cam"  # at t = 0 the frames come first


def test_camera_points_in_a_scenario_lie_on_opaque_objects_at_voxel_heights():
    log = I.simulate(*(lambda s: (s.world, s.route, s.ultrasound,
                                  I.depth_camera(**SMALL_CAM, noise=0.0)))(S.get_scenario("scenario1")),
                     seed=0)
    q = np.concatenate([_to_map(log.cam_points[i][log.cam_mask[i]], log.cam_pose[i])
                        for i in range(len(log.cam_time))])
    assert q.shape[0] > 1000
    assert q[:, 2].min() > 0.0 and q[:, 2].max() <= 2.0 + 1e-6
    on_pane_line = (np.abs(q[:, 0] - 3.0) < 0.01) & (q[:, 1] > 1.01) & (q[:, 1] < 2.99)
    assert not on_pane_line.any()
    box = (np.abs(q[:, 0] - 3.8) <= 0.25 + 1e-6) & (np.abs(q[:, 1] - 2.2) <= 0.25 + 1e-6)
    assert box.sum() > 50


# ------------------------------------------------------------------------------ scenarios


def test_scenarios_have_the_named_objects_and_geometry():
    s1 = S.get_scenario("scenario1")
    assert {"pane", "stand_left", "stand_right", "box", "wall", "room"} == set(s1.objects)
    p = s1.world["pane"]
    assert p.material == I.TRANSPARENT and np.isclose(np.hypot(*np.diff(p.vertices, axis=0)[0]), 2.0)
    assert (p.z_min, p.z_max) == (0.0, 1.0)
    s2 = S.get_scenario("scenario2")
    p2 = s2.world["pane"]
    assert np.isclose(np.hypot(*np.diff(p2.vertices, axis=0)[0]), 1.0) and p2.z_max == 0.5
    assert np.isclose(p2.vertices[:, 1].min(), 0.0)  # touches the wall y = 0: no gap
    assert S.get_scenario("scenario3").camera.blinded and not s2.camera.blinded
    rp = S.get_scenario("rotated_pane").world["pane"]
    d = np.diff(rp.vertices, axis=0)[0]
    assert np.isclose(abs(math.degrees(math.atan2(d[0], d[1]))), 70.0)
    wp = S.get_scenario("wall_protrusions")
    assert {"wall", "protrusion_1", "protrusion_2", "protrusion_3"} <= set(wp.objects)
    for name in S.SCENARIO_NAMES:
        sc = S.get_scenario(name)
        g = sc.grid()
        assert g.resolution == 0.03 and 5.0 < sc.duration < 30.0
        x0, y0, x1, y1 = sc.world.bounds()
        assert g.origin[0] < x0 and g.origin[1] < y0
        assert g.origin[0] + g.extent[0] > x1 and g.origin[1] + g.extent[1] > y1


def test_rotated_pane_never_echoes_although_the_sensors_face_it():
    sc = S.get_scenario("rotated_pane")
    log = I.simulate(sc.world, sc.route, sc.ultrasound, None, seed=0)
    pane = sc.world.index("pane")
    d = np.stack([np.cos(log.us_pose_true[:, 2]), np.sin(log.us_pose_true[:, 2])], -1)
    _, seg = I.cast_rays(sc.world, log.us_pose_true[:, :2], d)
    axis_on_pane = (seg >= 0) & (sc.world.seg_object[np.maximum(seg, 0)] == pane)
    assert np.sum(axis_on_pane) > 50  # the sensors look at the pane ...
    assert not np.any(log.us_object == pane)  # ... but never hear it
    assert np.all(log.us_true_range[axis_on_pane] > 0.0)
    # unrotated (scenario 1's pane), the same route hears it
    s1 = S.get_scenario("scenario1")
    log1 = I.simulate(s1.world, sc.route, sc.ultrasound, None, seed=0)
    assert np.sum(log1.us_object == s1.world.index("pane")) > 100
    # multipath changes readings (mirrored paths) and still never hears the pane
    mp = S.get_scenario("rotated_pane", specular="multipath")
    logm = I.simulate(mp.world, mp.route, mp.ultrasound, None, seed=0)
    assert not np.any(logm.us_object == pane)
    assert not np.array_equal(logm.us_true_range, log.us_true_range)


def test_wall_protrusions_echo_in_the_forward_cones():
    sc = S.get_scenario("wall_protrusions")
    log = I.simulate(sc.world, sc.route, sc.ultrasound, None, seed=0)
    prot = np.isin(log.us_object, [sc.world.index(f"protrusion_{i}") for i in (1, 2, 3)])
    fwd = np.abs(sc.ultrasound.mounts[log.us_sensor, 2]) < math.radians(20.0)
    assert np.sum(prot & fwd) > 10  # protrusions beside the robot read as obstacles ahead


# ------------------------------------------------------------------------------ errors


def _scenario1():
    return S.get_scenario("scenario1")


# (id, call, match): one bad input each; every error is a ValueError that names the argument
BAD_ARGUMENTS = [
    ("run_scenario-name", lambda: S.run_scenario("scenario9"), "name must be one of"),
    ("get_scenario-name", lambda: S.get_scenario(""), "name must be one of"),
    ("get_scenario-specular", lambda: S.get_scenario("scenario1", specular="diffuse"), "specular must be one of"),
    ("ultrasound_array-specular", lambda: I.ultrasound_array(specular="mirror"), "specular must be one of"),
    ("run_scenario-seed", lambda: S.run_scenario("scenario1", -1), "seed must be a non-negative int"),
    ("run_scenario-duration", lambda: S.run_scenario("scenario1", 0, duration=0.0), "duration must be > 0"),
    ("run_scenario-pose_noise", lambda: S.run_scenario("scenario1", 0, pose_noise=(-0.1, 0.0)),
     "pose_noise must be >= 0"),
    ("ultrasound_array-fov", lambda: I.ultrasound_array(fov=0.0), r"fov must lie in \(0"),
    ("depth_camera-hfov", lambda: I.depth_camera(hfov=4.0), r"hfov must lie in \(0"),
    ("depth_camera-vfov", lambda: I.depth_camera(vfov=-1.0), r"vfov must lie in \(0"),
    ("ultrasound_array-range", lambda: I.ultrasound_array(min_range=1.0, max_range=0.5),
     "max_range must be > min_range"),
    ("depth_camera-range", lambda: I.depth_camera(min_range=3.0, max_range=2.0), "max_range must be > min_range"),
    ("depth_camera-stride", lambda: I.depth_camera(stride=0), "stride must be a positive int"),
    ("depth_camera-frame_every", lambda: I.depth_camera(frame_every=1.5), "frame_every must be a positive int"),
    ("ultrasound_array-rate", lambda: I.ultrasound_array(rate=0.0), "rate must be > 0"),
    ("ultrasound_array-n_rays", lambda: I.ultrasound_array(n_rays=0), "n_rays must be a positive int"),
    ("ultrasound_array-range_noise", lambda: I.ultrasound_array(range_noise=-1.0), "range_noise must be >= 0"),
    ("ultrasound_array-mounts-shape", lambda: I.ultrasound_array(np.zeros((2, 2))),
     r"mounts must have shape \(\*, 3\)"),
    ("depth_camera-mounts-shape", lambda: I.depth_camera(np.zeros((1, 3))), r"mounts must have shape \(\*, 5\)"),
    ("ultrasound_array-mounts-empty", lambda: I.ultrasound_array(np.zeros((0, 3))), "mounts must hold at least one"),
    ("make_route-one-waypoint", lambda: I.make_route([(0.0, 0.0)]), "waypoints must hold at least 2"),
    ("make_route-repeated-waypoint", lambda: I.make_route([(0.0, 0.0), (0.0, 0.0)]), "waypoints must not repeat"),
    ("make_route-speed", lambda: I.make_route([(0.0, 0.0), (1.0, 0.0)], speed=0.0), "speed must be > 0"),
    ("make_route-dwell", lambda: I.make_route([(0.0, 0.0), (1.0, 0.0)], dwell=-1.0), "dwell must be >= 0"),
    ("pane-z", lambda: I.pane("p", (0, 0), (1, 0), z_min=1.0, z_max=1.0), "z_min must be < z_max"),
    ("make_object-material", lambda: I.make_object("x", [(0, 0), (1, 0)], material=2), "material must be OPAQUE"),
    ("pane-max_incidence", lambda: I.pane("p", (0, 0), (1, 0), max_incidence=2.0), r"max_incidence must lie in \(0"),
    ("make_object-closed-vertices", lambda: I.make_object("x", [(0, 0), (1, 0)], closed=True),
     "vertices must hold at least 3"),
    ("make_object-filled-open", lambda: I.make_object("x", [(0, 0), (1, 0), (1, 1)], filled=True),
     "filled requires closed"),
    ("wall-name", lambda: I.wall("", [(0, 0), (1, 0)]), "name must be a non-empty string"),
    ("box-size", lambda: I.box("b", (0, 0), (0.0, 1.0)), "size must be > 0"),
    ("make_world-duplicate-names",
     lambda: I.make_world([I.wall("w", [(0, 0), (1, 0)]), I.wall("w", [(0, 1), (1, 1)])]),
     "object names must be unique"),
    ("make_world-empty", lambda: I.make_world([]), "objects must hold at least one"),
    ("world-index", lambda: _scenario1().world.index("glass"), "no object named 'glass'"),
    ("simulate-world", lambda: I.simulate(None, _scenario1().route, _scenario1().ultrasound, _scenario1().camera),
     "world must be a World"),
    ("simulate-camera",
     lambda: I.simulate(_scenario1().world, _scenario1().route, _scenario1().ultrasound, "xtion"),
     "camera must be a DepthCamera or None"),
]


@pytest.mark.parametrize("call, match", [pytest.param(c, m, id=i) for i, c, m in BAD_ARGUMENTS])
def test_bad_arguments_raise_value_errors_naming_them(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_default_cameras_hold_every_ultrasound_cone_beyond_their_minimum_depth():
    # section III / Fig. 5 of Forouher et al.: the cameras' views hold the ultrasound cones;
    # here from 0.85 m out (the Xtion sees nothing nearer than 0.8 m) to the cones' 3 m reach
    us, cam = I.ultrasound_array(), I.depth_camera()
    near = I.cone_coverage(us, cam, n_range=601, n_bearing=141)
    assert near.shape == (us.n,) and np.all(near <= 0.86), near
    assert np.all(near >= cam.min_range - 0.05)  # the gap nearer than the minimum depth is real
    # the old two-camera rig (-29 ... 81 deg) left the outer cones' edges unseen at any range
    old = I.depth_camera([[0.20, 0.00, 0.60, 0.0, 0.0], [0.15, 0.10, 0.60, np.radians(52.0), 0.0]])
    assert np.isinf(I.cone_coverage(us, old)[[0, -1]]).all()
