"""MAVLink connection strings, checked before pymavlink sees them.

``pymavlink.mavutil.mavlink_connection`` takes almost any string: one it does not recognise
becomes a log to replay if a file of that name exists and a serial port otherwise, so a typo
surfaces as "No module named 'serial'"; an unresolvable ``udpout`` host surfaces only as a
heartbeat timeout.
:func:`parse_connection` accepts only the forms octopilot flies over and says what is wrong
with anything else, before a map is read or a socket opened:

- ``udpin:HOST:PORT`` (listen; PX4 SITL's offboard link sends to 14540), ``udpout:HOST:PORT``
  (send), ``udp:HOST:PORT`` (pymavlink's older spelling of ``udpin``),
- ``tcp:HOST:PORT`` (connect), ``tcpin:HOST:PORT`` (listen),
- a serial device, ``/dev/ttyACM0`` or ``COM3``, optionally ``,BAUD`` (default 115200, as
  pymavlink); serial links need pyserial.
"""

from __future__ import annotations

import ipaddress
import os
import re
import socket
import stat
from dataclasses import dataclass
from typing import Any

from ..errors import FlightError, InputError

__all__ = ["Connection", "parse_connection", "open_mavlink", "close_mavlink", "NETWORK_KINDS"]

#: the network prefixes accepted, as pymavlink spells them
NETWORK_KINDS = ("udpin", "udpout", "udp", "tcp", "tcpin")

_EXPECTED = ("expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or a serial device "
             "path (/dev/ttyACM0, COM3)")
_DIGITS = re.compile(r"[0-9]+")
_WINDOWS_PORT = re.compile(r"(\\\\\.\\)?COM[0-9]+", re.IGNORECASE)


@dataclass(frozen=True)
class Connection:
    """A checked connection string.

    Attributes
    ----------
    text : str, the string as given.
    kind : str, one of :data:`NETWORK_KINDS` or ``"serial"``.
    host : str or None, port : int or None, network links only.
    device : str or None, baud : int or None, serial links only (``baud`` None: pymavlink's
        default).
    """

    text: str
    kind: str
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None

    @property
    def device_arg(self) -> str:
        """The first argument of ``mavutil.mavlink_connection`` (serial: the bare path)."""
        return self.device if self.kind == "serial" and self.device else self.text

    def __str__(self) -> str:
        return self.text


def open_mavlink(connection: Connection, *, source_system: int, source_component: int,
                 what: str) -> Any:
    """Open a checked connection with pymavlink (MAVLink 2, the common dialect); one clear
    FlightError when pymavlink is missing or the link cannot be opened (``what`` names it)."""
    os.environ.setdefault("MAVLINK20", "1")  # PX4's links speak MAVLink 2
    try:
        from pymavlink import mavutil
    except ImportError:
        raise FlightError("flying needs pymavlink: pip install 'octopilot[fly]'") from None
    baud = {} if connection.baud is None else {"baud": connection.baud}
    try:
        return mavutil.mavlink_connection(connection.device_arg, source_system=source_system,
                                          source_component=source_component,
                                          dialect="common", **baud)
    except Exception as exc:  # pymavlink raises anything from bad strings and sockets
        raise FlightError(f"cannot open {what} {connection.text!r}: {exc}") from None


def close_mavlink(conn: Any) -> None:
    """Close a pymavlink connection, ignoring a socket already gone."""
    if conn is not None:
        try:
            conn.close()
        except OSError:
            pass


def parse_connection(text: object, name: str = "connect") -> Connection:
    """Check a pymavlink connection string; raise one clear error if it is not usable.

    Network links: the port is 1..65535 and the host resolves (IPv4, as pymavlink's sockets).
    Serial links: the device exists, is a character device we may open, and pyserial is
    installed.

    Parameters
    ----------
    text : str, the connection string.
    name : str, what to call it in errors (the CLI passes ``"--connect"``).

    Returns
    -------
    Connection

    Raises
    ------
    InputError
        The string has none of the accepted forms, a port or baud rate is out of range, the
        host does not resolve or the serial device is missing or not a serial device.
    FlightError
        A serial device is given but pyserial is not installed.

    Examples
    --------
    >>> parse_connection("udpin:0.0.0.0:14540")
    Connection(text='udpin:0.0.0.0:14540', kind='udpin', host='0.0.0.0', port=14540, device=None, baud=None)
    >>> parse_connection("udpin:0.0.0.0:0", "--connect")
    Traceback (most recent call last):
    ...
    octopilot.errors.InputError: --connect 'udpin:0.0.0.0:0': port must be a number 1..65535, got '0'
    """  # noqa: E501
    s = text if isinstance(text, str) else str(text)
    where = f"{name} {s!r}"
    kind, sep, rest = s.partition(":")
    if sep and kind in NETWORK_KINDS:
        parts = rest.split(":")
        if len(parts) != 2:  # pymavlink splits on every ':' (no IPv6 literals)
            raise InputError(f"{where}: expected {kind}:HOST:PORT")
        host, port = parts
        return Connection(s, kind, host=_check_host(host, where),
                          port=_check_port(port, where))
    if s.startswith("/") or _WINDOWS_PORT.match(s):
        device, baud = _serial_device(s, where)
        return Connection(s, "serial", device=device, baud=baud)
    hint = ""
    if re.fullmatch(r"[A-Za-z0-9.\-]+:[0-9]+", s):
        hint = f"; for UDP write udpin:{s} to listen or udpout:{s} to send"
    raise InputError(f"{where}: {_EXPECTED}{hint}")


def _check_port(text: str, where: str, *, lowest: int = 1) -> int:
    """``"14540"`` -> 14540; a port must be decimal digits in ``lowest..65535``."""
    if not _DIGITS.fullmatch(text) or not lowest <= int(text) <= 65535:
        raise InputError(f"{where}: port must be a number {lowest}..65535, got {text!r}")
    return int(text)


def _check_host(host: str, where: str) -> str:
    """Return ``host`` if it is an IPv4 address or a name that resolves to one."""
    if not host:
        raise InputError(f"{where}: HOST is empty")
    try:
        ipaddress.IPv4Address(host)
        return host
    except ValueError:
        pass
    try:
        socket.getaddrinfo(host, None, socket.AF_INET)
    except (OSError, UnicodeError):
        raise InputError(f"{where}: cannot resolve host {host!r} to an IPv4 address") from None
    return host


def _serial_device(text: str, where: str) -> tuple[str, int | None]:
    device, baud_text = text, None
    if "," in text and not os.path.exists(text):  # pymavlink's rule for DEVICE,BAUD
        device, baud_text = text.rsplit(",", 1)
        if not _DIGITS.fullmatch(baud_text) or int(baud_text) == 0:
            raise InputError(f"{where}: baud rate must be a positive integer, got {baud_text!r}")
    if ":" in device:  # pymavlink would open it as a UDP address
        raise InputError(f"{where}: a serial device path has no ':' "
                         "(give the baud rate as DEVICE,BAUD)")
    _check_device(device, where)
    try:
        import serial  # pyserial

        has_pyserial = hasattr(serial, "Serial")  # not PyPI's unrelated 'serial' package
    except ImportError:
        has_pyserial = False
    if not has_pyserial:
        raise FlightError(f"{where}: serial connections need pyserial: pip install pyserial")
    return device, None if baud_text is None else int(baud_text)


def _check_device(device: str, where: str) -> None:
    if _WINDOWS_PORT.fullmatch(device):
        if os.name != "nt":
            raise InputError(f"{where}: {device} is a Windows port name; serial devices here "
                             "are paths such as /dev/ttyACM0 or /dev/ttyUSB0")
        return  # Windows ports are not files; pyserial reports a missing one when opening
    try:
        st = os.stat(device)
    except FileNotFoundError:
        raise InputError(f"{where}: serial device {device} does not exist") from None
    except OSError as exc:
        raise InputError(f"{where}: cannot use serial device {device}: "
                         f"{exc.strerror or exc}") from None
    if not stat.S_ISCHR(st.st_mode):
        what = "a folder" if stat.S_ISDIR(st.st_mode) else "a file"
        raise InputError(f"{where}: {device} is {what}, not a serial device")
    if not os.access(device, os.R_OK | os.W_OK):
        raise InputError(f"{where}: no permission to read and write {device} (on Linux, "
                         "join the 'dialout' group)")
