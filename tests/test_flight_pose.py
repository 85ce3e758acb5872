"""Poses from outside the autopilot (SIH's ground truth, mocap, odometry) as real MAVLink bytes
over loopback UDP, and the vision forwarder's ODOMETRY as PX4 reads it."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest

pytest.importorskip("pymavlink")
pymap3d = pytest.importorskip("pymap3d")

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from octopilot.errors import InputError, VehicleTimeoutError  # noqa: E402
from octopilot.flight.pose import PoseLink, check_pose_url, quat_conj, quat_rotate  # noqa: E402
from octopilot.flight.sim import free_udp_port  # noqa: E402
from octopilot.flight.vision import VisionForwarder  # noqa: E402

REF = (47.397742, 8.545594, 489.4)


class Sender:
    """A MAVLink source (system 1, component 1) sending to one loopback port."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = port
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", self.port))

    def received(self, seconds: float = 1.0) -> list:
        rx = mavlink2.MAVLink(None)
        out, t0 = [], time.monotonic()
        while time.monotonic() - t0 < seconds:
            try:
                data, _ = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            out += rx.parse_buffer(data) or []
        return out

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def link_pair():
    port = free_udp_port()
    link = PoseLink(f"udpin:127.0.0.1:{port}", name="--truth", reference=REF, rate=50).open()
    sender = Sender(port)
    yield link, sender
    link.close()
    sender.close()


def hil_state(ned, q=(1.0, 0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0)):
    lat, lon, alt = pymap3d.ned2geodetic(*ned, *REF)
    return mavlink2.MAVLink_hil_state_quaternion_message(
        0, list(q), 0.0, 0.0, 0.0, int(round(lat * 1e7)), int(round(lon * 1e7)),
        int(round(alt * 1e3)), *(int(round(v * 100)) for v in vel), 0, 0, 0, 0, 0)


def wait_count(link: PoseLink, n: int, timeout: float = 2.0) -> None:
    t0 = time.monotonic()
    while link.count < n and time.monotonic() - t0 < timeout:
        time.sleep(0.01)
    assert link.count >= n


def test_sih_truth_becomes_local_ned_about_the_boot_point(link_pair):
    link, sender = link_pair
    # w < 0 (SIH sends it so): the same rotation, PX4 wants w >= 0
    h = math.sqrt(0.5)
    sender.send(hil_state((3.0, -2.0, -1.5), q=(-h, 0.0, 0.0, -h), vel=(1.0, 0.5, -0.2)))
    s = link.wait_first(2.0)
    # lat/lon in 1e-7 deg quantise to about a centimetre, alt to a millimetre
    assert s.position == pytest.approx([3.0, -2.0, -1.5], abs=0.02)
    assert s.q[0] >= 0 and s.q == pytest.approx([h, 0, 0, h])
    assert s.velocity == pytest.approx([1.0, 0.5, -0.2])
    assert s.kind == "HIL_STATE_QUATERNION"
    # and it asked the sender for 50 Hz (MAV_CMD_SET_MESSAGE_INTERVAL on this link)
    cmds = [m for m in sender.received(1.5) if m.get_type() == "COMMAND_LONG"]
    assert cmds and cmds[0].command == 511 and cmds[0].param1 == 115
    assert cmds[0].param2 == pytest.approx(20000)


def test_mocap_and_odometry_poses(link_pair):
    link, sender = link_pair
    sender.send(mavlink2.MAVLink_att_pos_mocap_message(0, [1.0, 0, 0, 0], 1.0, 2.0, -0.5))
    wait_count(link, 1)
    s = link.latest
    assert s.position.tolist() == [1.0, 2.0, -0.5] and s.velocity is None
    # odometry with a body-frame velocity: yawed 90 degrees, forward is east
    h = math.sqrt(0.5)
    nan = float("nan")
    sender.send(mavlink2.MAVLink_odometry_message(
        0, 20, 12, 4.0, 5.0, -1.0, [h, 0, 0, h], 2.0, 0.0, 0.0, nan, nan, nan,
        [nan] * 21, [nan] * 21, 0, 2, 100))
    wait_count(link, 2)
    s = link.latest
    assert s.kind == "ODOMETRY" and s.position.tolist() == [4.0, 5.0, -1.0]
    assert s.velocity == pytest.approx([0.0, 2.0, 0.0], abs=1e-9)


def test_malformed_poses_are_dropped(link_pair):
    link, sender = link_pair
    nan = float("nan")
    sender.send(mavlink2.MAVLink_att_pos_mocap_message(0, [1.0, 0, 0, 0], nan, 0.0, 0.0))
    sender.send(mavlink2.MAVLink_att_pos_mocap_message(0, [0.0, 0, 0, 0], 1.0, 0.0, 0.0))
    sender.send(mavlink2.MAVLink_att_pos_mocap_message(0, [1.0, 0, 0, 0], 1.0, 0.0, 0.0))
    wait_count(link, 1)
    time.sleep(0.2)
    assert link.count == 1 and link.errors == 2


def test_a_silent_source_is_one_clear_error():
    port = free_udp_port()
    with PoseLink(f"udpin:127.0.0.1:{port}", name="--vision") as link:
        with pytest.raises(VehicleTimeoutError,
                           match=rf"--vision udpin:127.0.0.1:{port}: no pose .* within 0.3 s"):
            link.wait_first(0.3)
        assert math.isinf(link.age)


@pytest.mark.parametrize("url,msg", [
    ("nope", "expected udpin:HOST:PORT"),
    ("udpin:127.0.0.1:0", "port must be a number"),
    ("udpout:no.such.host.invalid:14550", "cannot resolve host"),
])
def test_bad_pose_urls(url, msg):
    with pytest.raises(InputError, match=msg):
        check_pose_url(url, "--truth")


class Wire:
    """A stand-in autopilot link that keeps the bytes a forwarder sends."""

    def __init__(self) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=191)
        self.rx = mavlink2.MAVLink(None)
        self.msgs: list = []

    def send_message(self, fn) -> None:
        buf = []
        self.mav.file = type("F", (), {"write": lambda _s, b: buf.append(bytes(b))})()
        fn(self.mav)
        for b in buf:
            self.msgs += self.rx.parse_buffer(b) or []


def test_forwarder_sends_odometry_as_px4s_ekf2_takes_it(link_pair):
    link, sender = link_pair
    wire = Wire()
    fw = VisionForwarder(wire, link)
    fw.start()
    yaw = math.radians(30)
    q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    sender.send(hil_state((1.0, 2.0, -1.2), q=q, vel=(1.0, 0.0, 0.0)))
    wait_count(link, 1)
    t0 = time.monotonic()
    while not wire.msgs and time.monotonic() - t0 < 1:
        time.sleep(0.01)
    odo = [m for m in wire.msgs if m.get_type() == "ODOMETRY"]
    assert len(odo) == 1
    m = odo[0]
    assert (m.frame_id, m.child_frame_id, m.estimator_type, m.quality) == (20, 12, 2, 100)
    assert [m.x, m.y, m.z] == pytest.approx([1.0, 2.0, -1.2], abs=0.02)
    assert m.q[0] >= 0 and m.q == pytest.approx(q, abs=1e-6)
    assert math.isnan(m.pose_covariance[0])  # EKF2 then uses EKF2_EVP_NOISE
    # the velocity is in the body frame: rotated back it is the NED one
    assert quat_rotate(np.array(m.q), np.array([m.vx, m.vy, m.vz])) == \
        pytest.approx([1.0, 0.0, 0.0], abs=1e-6)
    # and the body velocity of a vehicle yawed 30 degrees flying north points 30 degrees left
    vb = quat_rotate(quat_conj(np.array(q)), np.array([1.0, 0.0, 0.0]))
    assert [m.vx, m.vy, m.vz] == pytest.approx(vb.tolist(), abs=1e-6)
    assert vb[1] < 0


def test_forwarder_rate_is_capped_and_stops(link_pair):
    link, sender = link_pair
    wire = Wire()
    fw = VisionForwarder(wire, link, max_rate=50.0)
    fw.start()
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.0:  # a 200 Hz source
        sender.send(hil_state((0.0, 0.0, -1.0)))
        time.sleep(0.005)
    time.sleep(0.1)
    n = fw.sent
    assert 35 <= n <= 56, n  # 50 Hz, whatever the source's rate
    fw.stop()
    sender.send(hil_state((0.0, 0.0, -1.0)))
    time.sleep(0.2)
    assert fw.sent == n
