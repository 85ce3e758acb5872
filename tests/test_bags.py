"""ROS 2 bags without ROS: a bag of the test zone seen by a simulated depth camera converts
back to the map it saw; plan and fly write bags that rosbags reads back with the right types;
bad bags are one error line."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")

from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from scipy import ndimage  # noqa: E402

from octopilot.bags import cloud_message, odometry_message, typestore  # noqa: E402
from octopilot.cli import main  # noqa: E402
from octopilot.occupancy import OCCUPIED, OccupancyMap  # noqa: E402
from octopilot.sensors import DepthCamera, rotation  # noqa: E402
from octopilot.testzone import test_zone_map  # noqa: E402

FRAMES = 45  # 3 s at 15 Hz


@pytest.fixture(scope="module")
def depth_bag(tmp_path_factory):
    """A bag (folder, MCAP) of depth clouds over the test zone with odometry at twice the
    rate, offset half a frame, so every cloud's pose is interpolated; and the cells hit."""
    truth = test_zone_map()
    cam = DepthCamera(width=212, height=120, noise=0.0)
    ts = typestore()
    d = tmp_path_factory.mktemp("bag")
    hit = np.zeros(truth.shape, bool)

    def pose_at(t):
        return np.array([-4.0 + 2.0 * t, -2.0 + 0.5 * t, 1.2]), 0.9 * t

    with Writer(d / "zone", version=8, storage_plugin=StoragePlugin.MCAP) as w:
        cc = w.add_connection("/camera/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        oc = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        for k in range(2 * FRAMES + 2):
            t = (k - 0.5) / 30.0
            pos, yaw = pose_at(t)
            ns = int((50 + t) * 1e9)
            q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
            w.write(oc, ns, ts.serialize_cdr(odometry_message(ts, ns, pos, q),
                                             "nav_msgs/msg/Odometry"))
        for k in range(FRAMES):
            t = k / 15.0
            pos, yaw = pose_at(t)
            f = cam.frame(truth, pos, rotation(yaw))
            idx = truth.index_of(f.points)
            hit[idx[:, 0], idx[:, 1], idx[:, 2]] = True
            ns = int((50 + t) * 1e9)
            w.write(cc, ns, ts.serialize_cdr(cloud_message(ts, f.points_body, ns, "base_link"),
                                             "sensor_msgs/msg/PointCloud2"))
        # a cloud long after the last pose: skipped and counted
        ns = int((50 + 9.0) * 1e9)
        w.write(cc, ns, ts.serialize_cdr(cloud_message(ts, f.points_body, ns, "base_link"),
                                         "sensor_msgs/msg/PointCloud2"))
    return d / "zone", truth, hit


def test_a_bag_of_depth_clouds_converts_back_to_what_was_seen(depth_bag, tmp_path, capsys):
    bag, truth, hit = depth_bag
    out = tmp_path / "built.bt"
    code = main(["convert", str(bag), "--cloud-topic", "/camera/points", "--pose-topic",
                 "/odom", "--resolution", str(truth.resolution), "-o", str(out), "-q"])
    assert code == 0, capsys.readouterr().err
    line = capsys.readouterr().out
    assert f"{FRAMES} clouds" in line and "1 skipped" in line, line
    built = OccupancyMap.load(out)
    occ = built.state == OCCUPIED
    # every occupied cell within one cell of a true occupied cell (world coordinates)
    near_true = ndimage.binary_dilation(truth.state == OCCUPIED, np.ones((3, 3, 3), bool))
    centres = built.cell_centers(np.argwhere(occ))
    assert truth.contains(centres.mean(axis=0))
    ti = truth.index_of(centres)
    inside = ((ti >= 0) & (ti < np.array(truth.shape))).all(axis=1)
    assert inside.all()
    assert near_true[ti[:, 0], ti[:, 1], ti[:, 2]].all()
    # at least 95% of the true surface cells the camera hit are found occupied
    bi = built.index_of(truth.cell_centers(np.argwhere(hit)))
    ok = ((bi >= 0) & (bi < np.array(built.shape))).all(axis=1)
    found = np.zeros(len(bi), bool)
    found[ok] = occ[bi[ok, 0], bi[ok, 1], bi[ok, 2]]
    assert found.mean() >= 0.95, found.mean()
    assert hit.sum() > 5000


def test_bad_bags_are_one_line(depth_bag, tmp_path, capsys):
    bag, truth, _ = depth_bag
    cases = [
        (["--cloud-topic", "/nope", "--pose-topic", "/odom"], "no topic /nope; it has"),
        (["--cloud-topic", "/odom", "--pose-topic", "/odom"],
         "/odom is nav_msgs/msg/Odometry, not sensor_msgs/msg/PointCloud2"),
        (["--cloud-topic", "/camera/points", "--pose-topic", "/camera/points"],
         "/camera/points is sensor_msgs/msg/PointCloud2, not a pose"),
        (["--cloud-topic", "/camera/points"], "give the poses as --pose-topic"),
        (["--cloud-topic", "/camera/points", "--tf", "map:base_link"], "no /tf topic"),
    ]
    for extra, needle in cases:
        code = main(["convert", str(bag), *extra, "-o", str(tmp_path / "x.bt"), "-q"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and needle in err[0], (extra, err)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a bag")
    code = main(["convert", str(junk), "--cloud-topic", "/p", "--pose-topic", "/o", "-o",
                 str(tmp_path / "x.bt")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "not a readable ROS 2 bag" in err[0], err


@pytest.mark.parametrize("suffix", [".mcap", ".db3"])
def test_plan_writes_a_bag_with_path_map_and_cloud(tmp_path, capsys, suffix):
    m = OccupancyMap.from_boxes([(1.0, 2.0, -1.0, 1.0, 0.0, 2.0)], resolution=0.1,
                                bounds=[-2, 4, -2, 2, 0, 2])
    bt = m.save(tmp_path / "m.bt")
    out = tmp_path / f"plan{suffix}"
    code = main(["plan", str(bt), "--start", "-1,0,1", "--goal", "3,0,1", "-o", str(out)])
    assert code == 0, capsys.readouterr().err
    assert out.is_file() and not list(tmp_path.glob(".plan*"))  # no leftover folder
    with AnyReader([out], default_typestore=typestore()) as r:
        types = {c.topic: c.msgtype for c in r.connections}
        assert types == {"/octopilot/plan": "nav_msgs/msg/Path",
                         "/octopilot/octomap": "octomap_msgs/msg/Octomap",
                         "/octopilot/map_cloud": "sensor_msgs/msg/PointCloud2"}
        msgs = {c.topic: r.deserialize(raw, c.msgtype) for c, _, raw in r.messages()}
    path = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z]
                     for p in msgs["/octopilot/plan"].poses])
    assert path[0].tolist() == [-1, 0, 1] and path[-1].tolist() == [3, 0, 1]
    octo = msgs["/octopilot/octomap"]
    assert octo.binary and octo.id == "OcTree" and octo.resolution == 0.1
    # the message's data is the .bt's tree: OctoMap reads it back as the same map
    octomap = pytest.importorskip("octomap")
    raw = bt.read_bytes()
    assert bytes(np.asarray(octo.data, np.int8).view(np.uint8)) == raw[raw.index(b"\ndata\n")
                                                                       + 6:]
    tree = octomap.OcTree(str(bt).encode())
    assert tree.getResolution() == 0.1
    cloud = msgs["/octopilot/map_cloud"]
    assert cloud.width == (m.state == OCCUPIED).sum()


def test_fly_logs_a_bag_of_its_flight(door_bt, tmp_path, capsys):
    pytest.importorskip("pymavlink")
    from test_flight_offboard import RATE, Sim

    bt = door_bt
    bag = tmp_path / "flight.mcap"
    with Sim("--map", str(bt), "--start", "0,-1.5,0", "--vehicle-radius", "0.2") as sim:
        code = main(["fly", str(bt), "--start", "0,-1.5,1", "--goal", "4,1.5,1.5", "--radius",
                     "0.2", "--connect", sim.url, "--setpoint-rate", str(RATE), "--log",
                     str(bag)])
    assert code == 0, capsys.readouterr().err
    with AnyReader([bag], default_typestore=typestore()) as r:
        types = {c.topic: c.msgtype for c in r.connections}
        counts = {c.topic: c.msgcount for c in r.connections}
        odom = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages()
                if c.topic == "/octopilot/odom"]
    assert types["/octopilot/pose"] == "geometry_msgs/msg/PoseStamped"
    assert types["/octopilot/odom"] == "nav_msgs/msg/Odometry"
    assert types["/octopilot/setpoint"] == "geometry_msgs/msg/PoseStamped"
    assert types["/octopilot/plan"] == "nav_msgs/msg/Path"
    assert counts["/octopilot/pose"] == counts["/octopilot/odom"] > 50
    last = odom[-1].pose.pose.position
    assert math.hypot(last.x - 4.0, last.y - 1.5) < 0.2 and last.z < 0.2  # landed at the goal
    stamps = [o.header.stamp.sec + 1e-9 * o.header.stamp.nanosec for o in odom]
    assert np.all(np.diff(stamps) >= 0)
