"""ROS bag conversion: bags written with rosbags' own writers, converted, and read back."""

import math
import re

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from jaxfusion import frames as F
from jaxfusion.io import log as L
from jaxfusion.io import rosbag as RB

T0 = 1_700_000_000  # s
KINDS = ["ros1", "sqlite3", "mcap"]


def _typestore(kind):
    if kind == "ros1":
        ts = get_typestore(Stores.ROS1_NOETIC)  # has no tf2_msgs: register TFMessage
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                       "tf2_msgs/msg/TFMessage"))
        return ts
    return get_typestore(Stores.ROS2_HUMBLE)


class _Msgs:
    """Builders of the messages the tests write, for one typestore."""

    def __init__(self, ts):
        self.ts, self.T = ts, ts.types

    def header(self, t, frame):
        sec = int(math.floor(t))
        stamp = self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))
        H = self.T["std_msgs/msg/Header"]
        if "seq" in H.__dataclass_fields__:
            return H(seq=0, stamp=stamp, frame_id=frame)
        return H(stamp=stamp, frame_id=frame)

    def vec(self, x, y, z):
        return self.T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)

    def quat(self, x, y, z, w):
        return self.T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)

    def yaw_q(self, yaw, pitch=0.0):
        cy, sy, cp, sp = math.cos(yaw / 2), math.sin(yaw / 2), math.cos(pitch / 2), math.sin(pitch / 2)
        return self.quat(-sy * sp, cy * sp, sy * cp, cy * cp)  # q = qz(yaw) * qy(pitch)

    def tf(self, t, transforms):
        out = []
        for parent, child, (x, y, z), q in transforms:
            out.append(self.T["geometry_msgs/msg/TransformStamped"](
                header=self.header(t, parent), child_frame_id=child,
                transform=self.T["geometry_msgs/msg/Transform"](translation=self.vec(x, y, z),
                                                                rotation=q)))
        return self.T["tf2_msgs/msg/TFMessage"](transforms=out)

    def range(self, t, frame, r, radiation=0):
        return self.T["sensor_msgs/msg/Range"](header=self.header(t, frame), radiation_type=radiation,
                                               field_of_view=0.4, min_range=0.05, max_range=4.0,
                                               range=r)

    def cloud(self, t, frame, pts, *, pad=4, bigendian=False):
        PF = self.T["sensor_msgs/msg/PointField"]
        pts = np.asarray(pts, np.float32)
        step = 12 + pad
        dt = np.dtype({"names": ["x", "y", "z"], "formats": [(">" if bigendian else "<") + "f4"] * 3,
                       "offsets": [0, 4, 8], "itemsize": step})
        rec = np.zeros(len(pts), dt)
        rec["x"], rec["y"], rec["z"] = pts.T
        fields = [PF(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
        return self.T["sensor_msgs/msg/PointCloud2"](
            header=self.header(t, frame), height=1, width=len(pts), fields=fields,
            is_bigendian=bigendian, point_step=step, row_step=step * len(pts),
            data=np.frombuffer(rec.tobytes(), np.uint8), is_dense=False)

    def image(self, t, frame, depth_mm):
        d = np.asarray(depth_mm, "<u2")
        h, w = d.shape
        return self.T["sensor_msgs/msg/Image"](header=self.header(t, frame), height=h, width=w,
                                               encoding="16UC1", is_bigendian=0, step=2 * w,
                                               data=np.frombuffer(d.tobytes(), np.uint8))

    def image32(self, t, frame, depth_m, bigendian=False):
        d = np.asarray(depth_m, (">" if bigendian else "<") + "f4")
        h, w = d.shape
        return self.T["sensor_msgs/msg/Image"](header=self.header(t, frame), height=h, width=w,
                                               encoding="32FC1", is_bigendian=int(bigendian),
                                               step=4 * w + 8,
                                               data=np.frombuffer(np.pad(d.view(np.uint8).reshape(h, -1),
                                                                         ((0, 0), (0, 8))).tobytes(),
                                                                  np.uint8))

    def info(self, t, frame, w, h, fx, fy, cx, cy):
        C = self.T["sensor_msgs/msg/CameraInfo"]
        names = C.__dataclass_fields__
        up = "K" in names
        kw = {("D" if up else "d"): np.zeros(5), ("K" if up else "k"): np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1.0]),
              ("R" if up else "r"): np.eye(3).reshape(-1), ("P" if up else "p"): np.zeros(12)}
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                          do_rectify=False)
        return C(header=self.header(t, frame), height=h, width=w, distortion_model="plumb_bob",
                 binning_x=0, binning_y=0, roi=roi, **kw)

    def odom(self, t, x, y, yaw):
        T = self.T
        pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                           orientation=self.yaw_q(yaw))
        twist = T["geometry_msgs/msg/Twist"](linear=self.vec(0, 0, 0), angular=self.vec(0, 0, 0))
        return T["nav_msgs/msg/Odometry"](
            header=self.header(t, "odom"), child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))

    def fix(self, t, lat, lon, status=0):
        T = self.T
        return T["sensor_msgs/msg/NavSatFix"](
            header=self.header(t, "gps"), status=T["sensor_msgs/msg/NavSatStatus"](status=status, service=1),
            latitude=lat, longitude=lon, altitude=0.0, position_covariance=np.zeros(9),
            position_covariance_type=0)


TYPES = {"/tf_static": "tf2_msgs/msg/TFMessage", "/tf": "tf2_msgs/msg/TFMessage",
         "/sonar_front": "sensor_msgs/msg/Range", "/sonar_rear": "sensor_msgs/msg/Range",
         "/camera/depth/points": "sensor_msgs/msg/PointCloud2",
         "/camera/depth/image_raw": "sensor_msgs/msg/Image",
         "/camera/depth/camera_info": "sensor_msgs/msg/CameraInfo",
         "/odom": "nav_msgs/msg/Odometry", "/fix": "sensor_msgs/msg/NavSatFix"}
OPTICAL_Q = (-0.5, 0.5, -0.5, 0.5)  # camera_link -> optical frame, as in every ROS driver
CLOUD = np.array([[0.1, -0.2, 2.0], [np.nan, 0.0, 1.0], [0.3, 0.4, 3.0]], np.float32)  # optical
DEPTH_MM = np.array([[1000, 0, 2500], [1200, 1300, 65535]], np.uint16)


def _messages(m, *, odom=True, corrupt=False, extra=()):
    """``[(topic, t, msg or raw bytes)]`` for a 1 s recording."""
    out = [("/tf_static", T0, m.tf(T0, [
        ("base_link", "sonar_front", (0.2, 0.1, 0.05), m.yaw_q(0.3)),
        ("base_link", "sonar_rear", (-0.2, 0.0, 0.05), m.yaw_q(math.pi)),
        ("base_link", "camera_link", (0.3, 0.0, 0.5), m.yaw_q(0.0, 0.2)),
        ("camera_link", "camera_depth_optical_frame", (0.0, 0.0, 0.0), m.quat(*OPTICAL_Q)),
    ]))]
    out.append(("/camera/depth/camera_info", T0 + 0.01,
                m.info(T0 + 0.01, "camera_depth_optical_frame", 3, 2, 300.0, 301.0, 1.5, 1.0)))
    for k in range(5):
        t = T0 + 0.1 + 0.2 * k
        out.append(("/tf", t, m.tf(t, [("odom", "base_link", (0.1 * k, 0.05 * k, 0.0), m.yaw_q(0.1 * k))])))
        if odom:
            out.append(("/odom", t + 0.001, m.odom(t + 0.001, 0.1 * k, 0.05 * k, 0.1 * k)))
        out.append(("/sonar_front", t + 0.002, m.range(t + 0.002, "sonar_front", 1.0 + 0.1 * k)))
        if corrupt and k == 2:
            out.append(("/sonar_rear", t + 0.003, b"\x00\x01\x02"))
        else:
            out.append(("/sonar_rear", t + 0.003, m.range(t + 0.003, "/sonar_rear",
                                                          math.inf if k == 4 else 2.0)))
        out.append(("/camera/depth/points", t + 0.004, m.cloud(t + 0.004, "camera_depth_optical_frame",
                                                               CLOUD)))
        out.append(("/camera/depth/image_raw", t + 0.005, m.image(t + 0.005, "camera_depth_optical_frame",
                                                                  DEPTH_MM)))
        out.append(("/fix", t + 0.006, m.fix(t + 0.006, 48.0 + 1e-5 * k, 11.0, status=-1 if k == 3 else 0)))
    out += list(extra)
    return sorted(out, key=lambda r: r[1])


def _write_bag(path, kind, msgs, types=TYPES):
    ts = _typestore(kind)
    if kind == "ros1":
        path = path.with_suffix(".bag")
        writer = Writer1(path)
    else:
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
    conns = {}
    with writer as w:
        for topic, t, msg in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, types[topic], typestore=ts)
            ns = int(round(t * 1e9))
            if isinstance(msg, bytes):
                data = msg
            elif kind == "ros1":
                data = ts.serialize_ros1(msg, types[topic])
            else:
                data = ts.serialize_cdr(msg, types[topic])
            w.write(conns[topic], ns, data)
    return path


def _bag(tmp_path, kind, **kw):
    return _write_bag(tmp_path / f"rec_{kind}", kind, _messages(_Msgs(_typestore(kind)), **kw))


@pytest.mark.parametrize("kind", KINDS)
def test_convert_every_message_type(tmp_path, kind):
    bag = _bag(tmp_path, kind)
    rep = RB.convert(bag, tmp_path / "log")
    assert rep.failed_by_topic() == {"/fix": 1}  # the NO_FIX message, named
    assert rep.failed[0].reason == "NavSatFix status is NO_FIX"
    assert rep.failed[0].timestamp == int(round((T0 + 0.1 + 0.2 * 3 + 0.006) * 1e9))
    assert rep.pose_source == "/odom"
    log = L.open_log(tmp_path / "log")
    assert log.metadata["base_frame"] == "base_link"
    s = log.sensors
    assert set(s.sensor_id) == {"/sonar_front", "/sonar_rear", "/camera/depth/points",
                                "/camera/depth/image_raw"}
    np.testing.assert_allclose(s.pose("/sonar_front"), (0.2, 0.1, 0.05, 0.3, 0.0, 0.0), atol=1e-9)
    np.testing.assert_allclose(s.pose("/sonar_rear")[:4], (-0.2, 0.0, 0.05, math.pi), atol=1e-9)
    assert s.type[s.index("/sonar_front")] == "ultrasound"
    # the optical frame becomes the camera body frame: mount is camera_link, x forward
    np.testing.assert_allclose(s.pose("/camera/depth/points"), (0.3, 0.0, 0.5, 0.0, 0.2, 0.0),
                               atol=1e-9)
    np.testing.assert_allclose(s.pose("/camera/depth/image_raw"), (0.3, 0.0, 0.5, 0.0, 0.2, 0.0),
                               atol=1e-9)

    r = log.read("ranges")
    front = r.sensor_id == "/sonar_front"
    np.testing.assert_allclose(r.range[front], 1.0 + 0.1 * np.arange(5), rtol=1e-6)
    assert r.range[~front][-1] == np.inf
    np.testing.assert_allclose(r.t[front], T0 + 0.102 + 0.2 * np.arange(5), rtol=0, atol=1e-6)
    assert np.all(r.min_range == np.float32(0.05)) and np.all(r.fov == np.float32(0.4))

    c = log.read("clouds")
    assert len(c) == 5
    want = np.stack([CLOUD[[0, 2], 2], -CLOUD[[0, 2], 0], -CLOUD[[0, 2], 1]], axis=-1)  # NaN dropped
    np.testing.assert_allclose(c.cloud(3), want, atol=1e-6)

    d = log.read("depth_images")
    assert len(d) == 5 and (d.fx[0], d.fy[0], d.cx[0], d.cy[0]) == (300.0, 301.0, 1.5, 1.0)
    np.testing.assert_allclose(d.image(0), DEPTH_MM.astype(np.float32) * np.float32(1e-3), rtol=1e-6)
    assert d.image(0)[0, 1] == 0.0

    p = log.read("poses")
    np.testing.assert_allclose(p.x, 0.1 * np.arange(5), atol=1e-12)
    np.testing.assert_allclose(p.yaw, 0.1 * np.arange(5), atol=1e-9)

    g = log.read("gps")
    assert len(g) == 4 and np.all(g.lon == 11.0)
    assert rep.converted["/sonar_front"] == 5 and rep.messages["/fix"] == 5


@pytest.mark.parametrize("kind", ["ros1", "mcap"])
def test_robot_pose_from_tf_when_there_is_no_odometry(tmp_path, kind):
    bag = _bag(tmp_path, kind, odom=False)
    rep = RB.convert(bag, tmp_path / "log", topics=["/sonar_front"])
    assert rep.pose_source == "tf"
    p = L.open_log(tmp_path / "log").read("poses")
    np.testing.assert_allclose(p.t, T0 + 0.1 + 0.2 * np.arange(5), atol=1e-6)
    np.testing.assert_allclose(p.y, 0.05 * np.arange(5), atol=1e-12)
    np.testing.assert_allclose(p.yaw, 0.1 * np.arange(5), atol=1e-9)


@pytest.mark.parametrize("kind", KINDS)
def test_corrupt_message_is_counted_and_named(tmp_path, kind):
    bag = _bag(tmp_path, kind, corrupt=True)
    rep = RB.convert(bag, tmp_path / "log", topics=["/sonar_rear", "/sonar_front"])
    bad = [f for f in rep.failed if f.topic == "/sonar_rear"]
    assert len(bad) == 1 and rep.n_failed == 1
    assert bad[0].timestamp == int(round((T0 + 0.1 + 0.2 * 2 + 0.003) * 1e9))
    assert bad[0].reason.startswith("cannot deserialise")
    assert rep.messages["/sonar_rear"] == 5 and rep.converted["/sonar_rear"] == 4
    assert "cannot deserialise" in rep.summary()
    r = L.open_log(tmp_path / "log").read("ranges")
    assert (r.sensor_id == "/sonar_rear").sum() == 4


def test_topics_chosen_by_name_and_by_type(tmp_path):
    bag = _bag(tmp_path, "sqlite3")
    rep = RB.convert(bag, tmp_path / "a", topics=["/sonar_rear"])
    log = L.open_log(tmp_path / "a")
    assert set(log.read("ranges").sensor_id) == {"/sonar_rear"}
    assert len(log.read("clouds")) == 0 and list(log.sensors.sensor_id) == ["/sonar_rear"]
    assert "/camera/depth/points" in rep.ignored_topics and "/tf_static" in rep.topics
    RB.convert(bag, tmp_path / "b", topics=["sensor_msgs/Range", "sensor_msgs/msg/PointCloud2"])
    log = L.open_log(tmp_path / "b")
    assert set(log.sensors.sensor_id) == {"/sonar_front", "/sonar_rear", "/camera/depth/points"}
    assert len(log.read("depth_images")) == 0 and len(log.read("clouds")) == 5
    with pytest.raises(ValueError, match=r"'/nope' is neither a topic of this bag nor a supported"):
        RB.convert(bag, tmp_path / "c", topics=["/nope"])
    assert not (tmp_path / "c").exists()


def test_sensor_without_transform_is_named_and_mounts_fill_in(tmp_path):
    m = _Msgs(_typestore("ros1"))
    types = dict(TYPES, **{"/sonar_side": "sensor_msgs/msg/Range"})
    extra = [("/sonar_side", T0 + 0.3 + 0.01 * k, m.range(T0 + 0.3 + 0.01 * k, "side_link", 1.5))
             for k in range(3)]
    bag = _write_bag(tmp_path / "rec", "ros1", _messages(m, extra=extra), types)
    rep = RB.convert(bag, tmp_path / "a", topics=["/sonar_side"])
    assert rep.failed_by_topic() == {"/sonar_side": 3}
    assert "no transform from 'base_link' to frame 'side_link'" in rep.failed[0].reason
    assert len(L.open_log(tmp_path / "a").read("ranges")) == 0
    rep = RB.convert(bag, tmp_path / "b", topics=["/sonar_side"],
                     mounts={"side_link": (0.0, 0.3, 0.1, math.pi / 2)}, sensor_types={"/sonar_side": "sonar"})
    log = L.open_log(tmp_path / "b")
    assert rep.n_failed == 0 and len(log.read("ranges")) == 3
    assert log.sensors.pose("/sonar_side")[:4] == (0.0, 0.3, 0.1, math.pi / 2)
    assert log.sensors.type[0] == "sonar"


@pytest.mark.parametrize("kind", KINDS)
def test_truncated_bag_raises_naming_the_file_and_writes_no_log(tmp_path, kind):
    bag = _bag(tmp_path, kind)
    if kind == "ros1":
        bad = tmp_path / "cut.bag"
        bad.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])
    else:
        bad = bag
        (f,) = [x for x in bag.iterdir() if x.suffix in (".db3", ".mcap")]
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(RB.BagError, match=re.escape(str(bad)) + r": cannot open bag") as e:
        RB.convert(bad, tmp_path / "log")
    assert e.value.file == str(bad)
    assert not (tmp_path / "log").exists()


def test_missing_or_foreign_file_is_refused(tmp_path):
    with pytest.raises(RB.BagError, match=r"missing\.bag: no such bag"):
        RB.convert(tmp_path / "missing.bag", tmp_path / "log")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(RB.BagError, match=r"notes\.txt: not a ROS bag"):
        RB.convert(tmp_path / "notes.txt", tmp_path / "log")


def test_ros2_storage_file_path_is_accepted(tmp_path):
    bag = _bag(tmp_path, "mcap")
    (f,) = bag.glob("*.mcap")
    rep = RB.convert(f, tmp_path / "log", topics=["/sonar_front"])
    assert rep.converted == {"/sonar_front": 5}


def test_decoders():
    m = _Msgs(_typestore("sqlite3"))
    pts = np.array([[1.0, 2.0, 3.0], [np.inf, 0.0, 0.0], [4.0, 5.0, 6.0]], np.float32)
    got = RB.pointcloud2_xyz(m.cloud(0.0, "f", pts, pad=8, bigendian=True))
    np.testing.assert_array_equal(got, pts[[0, 2]])
    cloud = m.cloud(0.0, "f", pts)
    cloud.fields = cloud.fields[:2]
    with pytest.raises(ValueError, match=r"no field 'z'"):
        RB.pointcloud2_xyz(cloud)
    cloud = m.cloud(0.0, "f", pts)
    cloud.data = cloud.data[:-1]
    with pytest.raises(ValueError, match=r"data holds 47 bytes, need 48"):
        RB.pointcloud2_xyz(cloud)
    d = np.array([[0.5, 1.5], [2.5, 0.0]], np.float32)
    np.testing.assert_array_equal(RB.depth_image_metres(m.image32(0.0, "f", d, bigendian=True)), d)
    img = m.image(0.0, "f", DEPTH_MM)
    img.encoding = "rgb8"
    with pytest.raises(ValueError, match=r"unsupported depth encoding 'rgb8'"):
        RB.depth_image_metres(img)
    r = F.quat_to_matrix(*OPTICAL_Q)
    np.testing.assert_allclose(F.yaw_pitch_roll(r @ F.OPTICAL_FROM_BODY), (0.0, 0.0, 0.0), atol=1e-12)


def test_out_of_order_stamps_are_sorted_and_invalid_readings_are_named(tmp_path):
    m = _Msgs(_typestore("sqlite3"))
    bad = m.range(T0 + 0.97, "sonar_front", 1.0)
    bad.min_range, bad.max_range = 3.0, 2.0
    extra = [("/sonar_front", T0 + 0.95, m.range(T0 + 0.96, "sonar_front", 0.5)),
             ("/sonar_front", T0 + 0.96, m.range(T0 + 0.955, "sonar_front", 0.6)),
             ("/sonar_front", T0 + 0.97, bad)]
    bag = _write_bag(tmp_path / "rec", "sqlite3", _messages(m, extra=extra))
    rep = RB.convert(bag, tmp_path / "a", topics=["/sonar_front"])
    (f,) = rep.failed
    assert f.timestamp == int(round((T0 + 0.97) * 1e9))
    assert f.reason.startswith("refused: max_range must be finite and >= min_range")
    r = L.open_log(tmp_path / "a").read("ranges")
    np.testing.assert_allclose(r.t[-2:], [T0 + 0.955, T0 + 0.96], atol=1e-6)
    np.testing.assert_allclose(r.range[-2:], [0.6, 0.5], rtol=1e-6)
    rep = RB.convert(bag, tmp_path / "b", topics=["/sonar_front"], stamp="bag")
    r = L.open_log(tmp_path / "b").read("ranges")
    np.testing.assert_allclose(r.t[-2:], [T0 + 0.95, T0 + 0.96], atol=1e-6)
    np.testing.assert_allclose(r.range[-2:], [0.5, 0.6], rtol=1e-6)


def _ring_bag(tmp_path, *, tf=True, frames=("sonar_0", "sonar_1", "sonar_2"), n=4, name="ring"):
    """A ROS 1 bag whose sonars all publish on ``/sonars``, each message with its own frame."""
    if (tmp_path / name).with_suffix(".bag").exists():
        return (tmp_path / name).with_suffix(".bag")
    m = _Msgs(_typestore("ros1"))
    out = []
    if tf:
        out.append(("/tf_static", T0, m.tf(T0, [("base_link", f, (0.1 * i, 0.0, 0.2), m.yaw_q(0.5 * i))
                                               for i, f in enumerate(frames)])))
    for k in range(n):
        for i, f in enumerate(frames):
            t = T0 + 0.1 * k + 0.01 * i + 0.01
            out.append(("/sonars", t, m.range(t, f, 1.0 + i)))
    return _write_bag(tmp_path / name, "ros1", out, {"/tf_static": TYPES["/tf_static"],
                                                       "/sonars": "sensor_msgs/msg/Range"})


def test_several_frames_on_one_topic_are_one_sensor_each(tmp_path):
    rep = RB.convert(_ring_bag(tmp_path), tmp_path / "log")
    assert rep.n_failed == 0
    log = L.open_log(tmp_path / "log")
    ids = ["/sonars:sonar_0", "/sonars:sonar_1", "/sonars:sonar_2"]
    assert sorted(log.sensors.sensor_id) == ids
    assert rep.sensors == {sid: sid.split(":")[1] for sid in ids}
    np.testing.assert_allclose(log.sensors.pose("/sonars:sonar_2")[:4], (0.2, 0.0, 0.2, 1.0), atol=1e-9)
    r = log.read("ranges")
    for i, sid in enumerate(ids):
        np.testing.assert_allclose(r.range[r.sensor_id == sid], 1.0 + i)


def test_mounts_override_tf_static_and_the_range_fields(tmp_path):
    mounts = {"sonar_1": {"x": 1.0, "y": 2.0, "z": 0.3, "yaw": 0.25, "roll": 0, "pitch": 0.1,
                          "fov": 0.5, "max_range": 3.0}}
    RB.convert(_ring_bag(tmp_path), tmp_path / "log", mounts=mounts)
    log = L.open_log(tmp_path / "log")
    assert log.sensors.pose("/sonars:sonar_1") == (1.0, 2.0, 0.3, 0.25, 0.1, 0.0)
    np.testing.assert_allclose(log.sensors.pose("/sonars:sonar_0")[:4], (0.0, 0.0, 0.2, 0.0), atol=1e-9)
    r = log.read("ranges")
    one = r.sensor_id == "/sonars:sonar_1"
    assert np.all(r.fov[one] == np.float32(0.5)) and np.all(r.max_range[one] == np.float32(3.0))
    assert np.all(r.min_range[one] == np.float32(0.05)) and np.all(r.fov[~one] == np.float32(0.4))


def test_no_transform_is_one_cause_with_a_count_and_an_empty_log_can_be_discarded(tmp_path):
    bag = _ring_bag(tmp_path, tf=False)
    rep = RB.convert(bag, tmp_path / "log", keep_empty=False)
    assert not rep.written and not (tmp_path / "log").exists()
    causes = rep.causes()
    assert [(c.topic, c.count, c.frame) for c in causes] == [("/sonars", 4, f"sonar_{i}") for i in range(3)]
    assert "no transform from 'base_link' to frame 'sonar_0'" in causes[0].reason
    assert "mounts=" not in causes[0].reason
    assert rep.summary().count("failed:") == 3 and "4 messages on /sonars" in rep.summary()
    rep = RB.convert(bag, tmp_path / "kept")
    assert rep.written and rep.n_sensor_rows == 0 and len(L.open_log(tmp_path / "kept").read("ranges")) == 0


def test_static_pose_gives_the_robot_pose_over_the_recording(tmp_path):
    rep = RB.convert(_ring_bag(tmp_path), tmp_path / "log", static_pose=(1.5, -2.0, 0.5))
    assert rep.pose_source == "static"
    p = L.open_log(tmp_path / "log").read("poses")
    np.testing.assert_allclose(p.t, [T0 + 0.01, T0 + 0.33], atol=1e-6)
    assert np.all(p.x == 1.5) and np.all(p.y == -2.0) and np.all(p.yaw == 0.5)
    with pytest.raises(ValueError, match=r"static_pose must be 3 finite numbers \(x, y, yaw\), got \(1.0, 2.0\)"):
        RB.convert(_ring_bag(tmp_path), tmp_path / "b", static_pose=(1, 2))


def test_mounts_file_json_and_yaml_read_the_same(tmp_path):
    (tmp_path / "m.json").write_text('{"sonar_0": {"x": 0.1, "y": 0, "z": 0.2, "roll": 0, "pitch": 0, "yaw": 1.5,'
                                     ' "min_range": 0.1}}')
    (tmp_path / "m.yaml").write_text("# metres and radians\nsonar_0: {x: 0.1, y: 0, z: 0.2, roll: 0, pitch: 0, "
                                     "yaw: 1.5, min_range: 0.1}\n")
    want = {"sonar_0": RB.Mount(0.1, 0.0, 0.2, 1.5, 0.0, 0.0, None, 0.1, None)}
    assert RB.load_mounts(tmp_path / "m.json") == RB.load_mounts(tmp_path / "m.yaml") == want
    rep = RB.convert(_ring_bag(tmp_path, frames=("sonar_0",), name="one"), tmp_path / "log", mounts=tmp_path / "m.yaml")
    assert rep.sensors == {"/sonars": "sonar_0"}  # one frame on the topic: the id is the topic
    assert L.open_log(tmp_path / "log").sensors.pose("/sonars")[:4] == (0.1, 0.0, 0.2, 1.5)


@pytest.mark.parametrize(("text", "match"), [
    ("sonar_0: {x: 0, y: 0, z: 0}\n", r"m\.yaml: frame 'sonar_0': field 'yaw': missing"),
    ("sonar_0: {x: 0, y: 0, z: 0, yaw: fast}\n", r"m\.yaml: frame 'sonar_0': field 'yaw': must be a number, got 'fast'"),
    ("sonar_0: {x: 0, y: 0, z: 0, yaw: true}\n", r"field 'yaw': must be a number, got True"),
    ("sonar_0: {x: 0, y: 0, z: 0, yaw: 0, heading: 1}\n", r"field 'heading': unknown field \(allowed: x, y, z"),
    ("sonar_0: {x: 0, y: 0, z: 0, yaw: 0, fov: 7}\n", r"field 'fov': must be in \(0, 2 pi\) radians"),
    ("sonar_0: {x: 0, y: 0, z: 0, yaw: 0, min_range: 2, max_range: 1}\n", r"field 'max_range': must be > min_range"),
    ("sonar_0: {x: 0, y: 0, z: 0, yaw: .nan}\n", r"field 'yaw': must be finite"),
    ("sonar_0: [0, 0, 0, 0]\n", r"m\.yaml: frame 'sonar_0': expected a mapping of x, y, z"),
    ("sonar_0: {x: 0, y: 0\n", r"m\.yaml: line \d+ column \d+: "),
    ("- sonar_0\n", r"m\.yaml: expected a mapping of frame_id -> \{x, y, z, roll, pitch, yaw\}, got list"),
])
def test_bad_mounts_file_names_the_file_frame_and_field(tmp_path, text, match):
    (tmp_path / "m.yaml").write_text(text)
    with pytest.raises(RB.MountsError, match=match):
        RB.load_mounts(tmp_path / "m.yaml")


def test_bad_mounts_json_and_missing_file_and_unknown_frame(tmp_path):
    (tmp_path / "m.json").write_text('{"sonar_0": {"x": 0,}}')
    with pytest.raises(RB.MountsError, match=r"m\.json: line 1 column 21: Expecting property name"):
        RB.load_mounts(tmp_path / "m.json")
    with pytest.raises(RB.MountsError, match=r"nope\.yaml: no such mounts file"):
        RB.load_mounts(tmp_path / "nope.yaml")
    (tmp_path / "m.yaml").write_text("sonar_9: {x: 0, y: 0, z: 0, yaw: 0}\n")
    with pytest.raises(RB.MountsError, match=r"m\.yaml: frame 'sonar_9': no converted sensor has this frame_id, "
                                             r"topic or id \(the sensors' frames are \['sonar_0', 'sonar_1'"):
        RB.convert(_ring_bag(tmp_path), tmp_path / "log", mounts=tmp_path / "m.yaml")
    assert not (tmp_path / "log").exists()
    with pytest.raises(RB.MountsError, match=r"mounts: frame 'sonar_0': must be 4 to 6 finite numbers"):
        RB.convert(_ring_bag(tmp_path), tmp_path / "log", mounts={"sonar_0": (1, 2)})


def test_a_metadata_yaml_with_an_empty_message_type_is_a_bag_error(tmp_path):
    # found by fuzzing (benchmarks/fuzz_readers.py): "type:" left empty reached the user as
    # AttributeError: 'NoneType' object has no attribute 'strip'
    bag = _bag(tmp_path, "mcap")
    meta = bag / "metadata.yaml"
    meta.write_text(meta.read_text().replace("type: sensor_msgs/msg/PointCloud2", "type:", 1))
    with pytest.raises(RB.BagError, match=re.escape(str(bag)) + r": cannot open bag: connection \d+ has topic "
                                          r"'/camera/depth/points' and message type None"):
        RB.convert(bag, tmp_path / "log")
    assert not (tmp_path / "log").exists()
