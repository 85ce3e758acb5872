"""Connection strings: checked before pymavlink sees them, one clear line from the CLI."""

from __future__ import annotations

import os
import sys
import types

import pytest

from octopilot.cli import main
from octopilot.errors import FlightError, InputError
from octopilot.flight.connection import parse_connection
from octopilot.flight.sim import parse_address
from octopilot.occupancy import OccupancyMap

EXPECTED = ("expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or a serial device "
            "path (/dev/ttyACM0, COM3)")
UNRESOLVABLE = "no-such-host.invalid"  # RFC 6761: never resolves
posix_only = pytest.mark.skipif(os.name == "nt", reason="POSIX device paths")


@pytest.fixture
def pyserial(monkeypatch):
    """pyserial as installed, without needing it: a module with a ``Serial`` class."""
    monkeypatch.setitem(sys.modules, "serial", types.SimpleNamespace(Serial=object))


@pytest.fixture
def no_pyserial(monkeypatch):
    monkeypatch.setitem(sys.modules, "serial", None)


# -- accepted forms ---------------------------------------------------------------------------
@pytest.mark.parametrize("text,kind,host,port", [
    ("udpin:0.0.0.0:14540", "udpin", "0.0.0.0", 14540),
    ("udpout:127.0.0.1:14580", "udpout", "127.0.0.1", 14580),
    ("udp:localhost:14550", "udp", "localhost", 14550),
    ("tcp:127.0.0.1:5760", "tcp", "127.0.0.1", 5760),
    ("tcpin:0.0.0.0:1", "tcpin", "0.0.0.0", 1),
    ("udpin:127.0.0.1:65535", "udpin", "127.0.0.1", 65535),
])
def test_network_forms(text, kind, host, port):
    c = parse_connection(text)
    assert (c.kind, c.host, c.port, c.device, c.baud) == (kind, host, port, None, None)
    assert c.device_arg == text == str(c)


@posix_only
@pytest.mark.parametrize("text,baud", [("/dev/null", None), ("/dev/null,57600", 57600)])
def test_serial_device_with_optional_baud(pyserial, text, baud):
    c = parse_connection(text)
    assert (c.kind, c.device, c.baud, c.host, c.port) == ("serial", "/dev/null", baud, None, None)
    assert c.device_arg == "/dev/null"  # the baud rate goes to pymavlink on its own


# -- rejected forms ---------------------------------------------------------------------------
@pytest.mark.parametrize("text,msg", [
    ("bogus", EXPECTED),
    ("", EXPECTED),
    ("UDPIN:127.0.0.1:14540", EXPECTED),  # pymavlink's prefixes are lower case
    ("udpbcast:255.255.255.255:14550", EXPECTED),
    ("flight.tlog", EXPECTED),  # pymavlink would replay a log
    ("127.0.0.1:14540", EXPECTED + "; for UDP write udpin:127.0.0.1:14540 to listen or "
                                   "udpout:127.0.0.1:14540 to send"),
    ("udpin:127.0.0.1", "expected udpin:HOST:PORT"),
    ("udpin:::1:14540", "expected udpin:HOST:PORT"),
    ("tcp::5760", "HOST is empty"),
    ("udpin:127.0.0.1:0", "port must be a number 1..65535, got '0'"),
    ("udpin:127.0.0.1:70000", "port must be a number 1..65535, got '70000'"),
    ("udpout:127.0.0.1:x", "port must be a number 1..65535, got 'x'"),
    ("udpin:127.0.0.1:+14540", "port must be a number 1..65535, got '+14540'"),
    ("udpin:127.0.0.1: 14540", "port must be a number 1..65535, got ' 14540'"),
    (f"udpout:{UNRESOLVABLE}:14540",
     f"cannot resolve host '{UNRESOLVABLE}' to an IPv4 address"),
])
def test_rejected_network_strings(text, msg):
    with pytest.raises(InputError) as err:
        parse_connection(text, "--connect")
    assert str(err.value) == f"--connect {text!r}: {msg}"


@posix_only
@pytest.mark.parametrize("text,msg", [
    ("/dev/octopilot-no-such-tty", "serial device /dev/octopilot-no-such-tty does not exist"),
    ("/dev/octopilot-no-such-tty,57600",
     "serial device /dev/octopilot-no-such-tty does not exist"),
    ("/dev/null,fast", "baud rate must be a positive integer, got 'fast'"),
    ("/dev/null,0", "baud rate must be a positive integer, got '0'"),
    ("/dev/null:57600", "a serial device path has no ':' (give the baud rate as DEVICE,BAUD)"),
    ("/dev", "/dev is a folder, not a serial device"),
    ("COM3", "COM3 is a Windows port name; serial devices here are paths such as "
             "/dev/ttyACM0 or /dev/ttyUSB0"),
])
def test_rejected_serial_devices(pyserial, text, msg):
    with pytest.raises(InputError) as err:
        parse_connection(text, "--connect")
    assert str(err.value) == f"--connect {text!r}: {msg}"


@posix_only
def test_a_regular_file_is_not_a_serial_device(pyserial, tmp_path):
    f = tmp_path / "flight.bin"
    f.write_bytes(b"")
    with pytest.raises(InputError, match="is a file, not a serial device"):
        parse_connection(str(f))


@posix_only
def test_serial_device_without_permission(pyserial, monkeypatch):
    monkeypatch.setattr(os, "access", lambda path, mode: False)
    with pytest.raises(InputError, match=r"no permission to read and write /dev/null"):
        parse_connection("/dev/null")


@posix_only
@pytest.mark.parametrize("module", [None, types.SimpleNamespace()],
                         ids=["absent", "unrelated 'serial' package"])
def test_serial_needs_pyserial(monkeypatch, module):
    monkeypatch.setitem(sys.modules, "serial", module)
    with pytest.raises(FlightError) as err:
        parse_connection("/dev/null", "--connect")
    assert str(err.value) == \
        "--connect '/dev/null': serial connections need pyserial: pip install pyserial"


def test_client_checks_its_connection_string_when_made():
    from octopilot.flight.offboard import OffboardClient

    with pytest.raises(InputError, match=r"^connect 'bogus': expected udpin:HOST:PORT"):
        OffboardClient("bogus")


@posix_only
def test_serial_link_opens_through_pymavlink_with_the_baud_rate(monkeypatch):
    # a pseudo-terminal stands in for a telemetry radio: the link opens as serial (not as
    # "No module named 'serial'") and waits for a HEARTBEAT that never comes
    mavutil = pytest.importorskip("pymavlink.mavutil")
    pytest.importorskip("serial")
    from octopilot.errors import VehicleTimeoutError
    from octopilot.flight.offboard import OffboardClient

    opened = []
    real = mavutil.mavlink_connection

    def spy(*args, **kwargs):
        conn = real(*args, **kwargs)
        opened.append((type(conn).__name__, conn.device, conn.baud))
        return conn

    monkeypatch.setattr(mavutil, "mavlink_connection", spy)
    master, slave = os.openpty()
    try:
        tty = os.ttyname(slave)
        with pytest.raises(VehicleTimeoutError, match="no HEARTBEAT"):
            OffboardClient(f"{tty},57600", heartbeat_timeout=0.3).connect()
        assert opened == [("mavserial", tty, 57600)]
    finally:
        os.close(master)
        os.close(slave)


# -- sim addresses ----------------------------------------------------------------------------
def test_sim_addresses():
    assert parse_address("127.0.0.1:0", "--bind", bind=True) == ("127.0.0.1", 0)
    assert parse_address("localhost:14540", "--target") == ("localhost", 14540)
    with pytest.raises(InputError, match=r"^--target '127.0.0.1:0': port must be a number 1"):
        parse_address("127.0.0.1:0", "--target")


# -- the command line -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def map_file(tmp_path_factory):
    m = OccupancyMap.from_boxes([(1.5, 1.7, -3, 3, 0, 1)], resolution=0.1,
                                bounds=[-1, 5, -3, 3, 0, 3])
    return str(m.save(tmp_path_factory.mktemp("conn") / "wall.bt"))


def one_error_line(capsys) -> str:
    out, err = capsys.readouterr()
    assert out == "", out  # refused before planning: no "plan:" line
    assert err.startswith("octopilot: error: ") and err.endswith("\n") and err.count("\n") == 1, err
    return err[len("octopilot: error: "):-1]


@pytest.mark.parametrize("connect,msg", [
    ("bogus", EXPECTED),
    ("udpin:0.0.0.0:0", "port must be a number 1..65535, got '0'"),
    ("udpin:0.0.0.0:70000", "port must be a number 1..65535, got '70000'"),
    ("udpin:0.0.0.0:x", "port must be a number 1..65535, got 'x'"),
    pytest.param("/dev/octopilot-no-such-tty",
                 "serial device /dev/octopilot-no-such-tty does not exist", marks=posix_only),
])
def test_cli_fly_refuses_a_bad_connection_string(map_file, connect, msg, capsys):
    code = main(["fly", map_file, "--start", "0,0,1", "--goal", "4,0,2",
                 "--heartbeat-timeout", "0.2", "--connect", connect])
    assert one_error_line(capsys) == f"--connect {connect!r}: {msg}"
    assert code == 2


@posix_only
def test_cli_fly_names_pyserial_for_a_serial_device(map_file, no_pyserial, capsys):
    code = main(["fly", map_file, "--start", "0,0,1", "--goal", "4,0,2",
                 "--connect", "/dev/null,57600"])
    assert one_error_line(capsys) == ("--connect '/dev/null,57600': serial connections need "
                                      "pyserial: pip install pyserial")
    assert code == 2


@pytest.mark.parametrize("argv,msg", [
    (["--target", "127.0.0.1:0"], "--target '127.0.0.1:0': port must be a number 1..65535, "
                                  "got '0'"),
    (["--bind", "127.0.0.1:x"], "--bind '127.0.0.1:x': port must be a number 0..65535, got 'x'"),
    (["--bind", ":14580"], "--bind ':14580': HOST is empty"),
    (["--target", f"{UNRESOLVABLE}:14540"],
     f"--target '{UNRESOLVABLE}:14540': cannot resolve host '{UNRESOLVABLE}' to an IPv4 address"),
])
def test_cli_sim_refuses_a_bad_address(argv, msg, capsys):
    code = main(["sim", *argv, "--duration", "0.1"])
    assert one_error_line(capsys) == msg
    assert code == 2
