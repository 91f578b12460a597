"""The RTDE wire format: framing, package types, and the type of every variable.

A package is ``>H size`` (including the 3-byte header), ``>B type``, then the payload, all
big-endian (Universal Robots, "Real-Time Data Exchange (RTDE) Guide", protocol version 2).
The loopback controller serves it and the backend's pre-flight probe speaks it; ``ur_rtde``
itself decodes data packages with its own type table, so the types here must be the ones the
real controller reports.
"""

from __future__ import annotations

import re
import socket
import struct
from typing import Any

HEADER = struct.Struct(">HB")

# package types (ASCII letters)
REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
SETUP_OUTPUTS = ord("O")
SETUP_INPUTS = ord("I")
START = ord("S")
PAUSE = ord("P")

# RTDE type name -> struct format of one value
FORMATS = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}

_OUTPUTS = {
    "VECTOR6D": (
        "target_q target_qd target_qdd target_current target_moment actual_q actual_qd actual_qdd "
        "actual_current actual_moment joint_control_output actual_TCP_pose actual_TCP_speed "
        "actual_TCP_force target_TCP_pose target_TCP_speed joint_temperatures actual_joint_voltage "
        "ft_raw_wrench payload_inertia actual_current_as_torque"
    ),
    "VECTOR3D": "actual_tool_accelerometer payload_cog elbow_position elbow_velocity",
    "DOUBLE": (
        "timestamp actual_execution_time speed_scaling target_speed_fraction actual_momentum "
        "actual_main_voltage actual_robot_voltage actual_robot_current standard_analog_input0 "
        "standard_analog_input1 standard_analog_output0 standard_analog_output1 payload"
    ),
    "INT32": "robot_mode safety_mode",
    "UINT32": "runtime_state robot_status_bits safety_status_bits output_bit_registers0_to_31 "
    "output_bit_registers32_to_63",
    "UINT64": "actual_digital_input_bits actual_digital_output_bits",
    "VECTOR6INT32": "joint_mode",
}
OUTPUT_TYPES: dict[str, str] = {n: t for t, names in _OUTPUTS.items() for n in names.split()}
INPUT_TYPES: dict[str, str] = {
    "external_force_torque": "VECTOR6D",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
}
_REGISTER = re.compile(r"^(input|output)_(int|double)_register_(\d+)$")


def var_type(name: str, *, direction: str) -> str | None:
    """The RTDE type of an ``output`` or ``input`` variable, or None when the controller has none."""
    m = _REGISTER.match(name)
    if m and m.group(1) == direction and int(m.group(3)) < 48:
        return "INT32" if m.group(2) == "int" else "DOUBLE"
    return (OUTPUT_TYPES if direction == "output" else INPUT_TYPES).get(name)


def pack(kind: int, payload: bytes = b"") -> bytes:
    return HEADER.pack(HEADER.size + len(payload), kind) + payload


def pack_values(types: list[str], values: list[Any]) -> bytes:
    out = []
    for t, v in zip(types, values, strict=False):
        fmt = FORMATS[t]
        out.append(struct.pack(">" + fmt, *(v if fmt[0].isdigit() else (v,))))
    return b"".join(out)


def unpack_values(types: list[str], data: bytes) -> list[Any]:
    """Values of ``types`` from ``data``; a payload cut short (ur_rtde sends only what it sets) stops early."""
    out, off = [], 0
    for t in types:
        fmt = ">" + FORMATS[t]
        n = struct.calcsize(fmt)
        if off + n > len(data):
            break
        v = struct.unpack_from(fmt, data, off)
        out.append(list(v) if len(v) > 1 else v[0])
        off += n
    return out


def recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("peer closed the connection")
        buf += chunk
    return bytes(buf)


def recv_package(sock: socket.socket) -> tuple[int, bytes]:
    size, kind = HEADER.unpack(recv_exact(sock, HEADER.size))
    if size < HEADER.size:
        raise ConnectionError(f"bad RTDE package size {size}")
    return kind, recv_exact(sock, size - HEADER.size)
