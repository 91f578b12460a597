"""A loopback UR controller: the real protocols, a kinematic UR5e behind them.

It serves, on one address, what ``ur_rtde`` 1.6 talks to on a real e-Series controller:

- RTDE on 30004 (``wire.py``): protocol version, controller version, output and input recipes
  (input recipe ids handed out 1..N in setup order), start/pause, data packages both ways;
- the dashboard server on 29999 (a line protocol: PolyscopeVersion, programState, stop, ...);
- the script port 30003, which receives the uploaded URScript (``def rtde_control(): ... end``);
  once it has arrived the program is PLAYING (``runtime_state`` 2) and the controller runs the
  control script's main loop itself: the command in ``input_int_register_0``, its values in the
  input double registers, the answer in ``output_int_register_0`` (1 ready, 2 done);
- the Robotiq 2F-85 URCap socket on 63352 (``SET ACT/GTO/POS/SPE/FOR``, ``GET POS/STA/OBJ``).

servoL/servoJ/speedL/moveJ/moveL move a kinematic arm (``kinematics.py``: the controller's
``get_inverse_kin`` near the current joints, joint speed capped), so ``actual_TCP_pose`` follows.
servoStop/speedStop/stopL/stopJ hold the arm; stopScript ends the program (``runtime_state`` 1).

The ports are fixed by the client, so each instance binds its own loopback address
(127.0.0.2, 127.0.0.3, ...). Run it yourself to try the rtde backend without an arm::

    python -m ravla_ur5e.rtde.loopback --host 127.0.0.2 --events /tmp/events.jsonl

``--silent`` accepts connections and never answers (the peer ur_rtde's constructor hangs on);
``--silent-port 30004`` does so on one port only. ``--silent-after N`` answers the first N
connections (of every port, or of the ``--silent-port`` ones) and is silent on the later ones:
``--silent-after 1`` answers the backend's pre-flight probe and then goes silent for ur_rtde's
own handshake, the controller that used to hang ``ravla run``.
Every processed command is appended to the events file as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import struct
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ravla_ur5e import robot
from ravla_ur5e.rtde import kinematics as kin
from ravla_ur5e.rtde import wire

log = logging.getLogger(__name__)

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT, GRIPPER_PORT = 30004, 29999, 30003, 63352
CONTROLLER_VERSION = (5, 15, 0, 12345)  # an e-Series controller: ur_rtde then defaults to 500 Hz
POLYSCOPE = "URSoftware 5.15.0.12345 (Sep 11 2023)"
SERIAL = "20235500001"

# control-script command ids (ur_rtde's RTDE::RobotCommand::Type)
NO_CMD, MOVEJ, MOVEL, SPEEDJ, SPEEDL, SERVOJ, SPEED_STOP, SERVO_STOP, SERVOL = 0, 1, 3, 9, 10, 11, 15, 16, 24
SET_TCP, STOPL, STOPJ, SET_WATCHDOG, WATCHDOG, STOP_SCRIPT = 29, 33, 34, 35, 99, 255
REALTIME = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58}  # the script signals ready after these, never done
NAMES = {
    MOVEJ: "moveJ",
    MOVEL: "moveL",
    SPEEDJ: "speedJ",
    SPEEDL: "speedL",
    SERVOJ: "servoJ",
    SPEED_STOP: "speedStop",
    SERVO_STOP: "servoStop",
    SERVOL: "servoL",
    STOPL: "stopL",
    STOPJ: "stopJ",
    SET_WATCHDOG: "setWatchdog",
    STOP_SCRIPT: "stopScript",
    SET_TCP: "setTcp",
}

PLAYING, STOPPED = 2, 1  # runtime_state
ROBOT_MODE_RUNNING, SAFETY_NORMAL = 7, 1
JOINT_SPEED_MAX = 3.14  # rad/s, the UR5e's joint speed limit


class Arm:
    """The controller's state: joints, registers, program, gripper. One lock guards it all."""

    def __init__(self, q0: np.ndarray, events: Path | None):
        self.lock = threading.Lock()
        self.t0 = time.monotonic()
        self.q = np.array(q0, dtype=np.float64)
        self.qd = np.zeros(6)
        self.target_q = self.q.copy()
        self.tcp_speed = np.zeros(6)
        self.mode = "idle"  # idle | servo | speedl | speedj | move
        self.move_speed = 1.05
        self.velocity = np.zeros(6)
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.runtime_state = STOPPED
        self.executing = False
        self.move_pending_done = False
        self.gripper = {"ACT": 0, "GTO": 0, "POS": 0, "SPE": 255, "FOR": 255, "PRE": 0}
        self.gripper_pos = 0.0
        self._events = open(events, "a", buffering=1) if events else None  # noqa: SIM115
        self.tcp_offset = np.eye(4)  # flange -> TCP, set by setTcp
        self.tcp_pose = self.fk(self.q)

    def fk(self, q: np.ndarray) -> np.ndarray:
        T = kin.fk_matrix(q) @ self.tcp_offset
        return np.concatenate([T[:3, 3], kin.matrix_to_rotvec(T[:3, :3])])

    def ik(self, pose: np.ndarray) -> tuple[np.ndarray, bool]:
        """The controller's get_inverse_kin(pose, qnear=actual_q), for the TCP."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = kin.rotvec_to_matrix(pose[3:]), pose[:3]
        F = T @ np.linalg.inv(self.tcp_offset)
        return kin.ik(np.concatenate([F[:3, 3], kin.matrix_to_rotvec(F[:3, :3])]), self.q)

    # -- events -------------------------------------------------------------------------------
    def event(self, kind: str, **fields: Any) -> None:
        log.info("%s %s", kind, fields)
        if self._events is not None:
            self._events.write(json.dumps({"t": round(time.monotonic() - self.t0, 4), "event": kind, **fields}) + "\n")

    # -- program --------------------------------------------------------------------------------
    def start_program(self, nbytes: int) -> None:
        with self.lock:
            self.runtime_state = PLAYING
            self.executing = False
            self.out_int[0] = 1
            self.event("script", bytes=nbytes)

    def stop_program(self, why: str) -> None:
        with self.lock:
            self._hold()
            if self.runtime_state == PLAYING:
                self.event("program_stopped", why=why)
            self.runtime_state = STOPPED

    def _hold(self) -> None:
        self.mode = "idle"
        self.target_q = self.q.copy()
        self.velocity = np.zeros(6)

    def _process(self, cmd: int) -> bool:
        """One command of the control script; False ends the program."""
        d = self.in_double
        if cmd == SERVOL:
            pose = np.array(d[0:6])
            q, ok = self.ik(pose)
            if not ok:
                self.event("ik_failed", pose=[round(v, 5) for v in pose])
                self._hold()
                return False  # get_inverse_kin raises on the controller: the script stops
            self.target_q, self.mode = q, "servo"
        elif cmd == SERVOJ:
            self.target_q, self.mode = np.array(d[0:6]), "servo"
        elif cmd == SPEEDL:
            self.velocity, self.mode = np.array(d[0:6]), "speedl"
        elif cmd == SPEEDJ:
            self.velocity, self.mode = np.array(d[0:6]), "speedj"
        elif cmd in (MOVEJ, MOVEL):
            if cmd == MOVEJ:
                q = np.array(d[0:6])
            else:
                q, ok = self.ik(np.array(d[0:6]))
                if not ok:
                    self.event("ik_failed", pose=d[0:6])
                    return False
            self.target_q, self.mode, self.move_speed = q, "move", max(float(d[6]), 1e-3)
            self.move_pending_done = True
        elif cmd == SET_TCP:
            self.tcp_offset = np.eye(4)
            self.tcp_offset[:3, :3], self.tcp_offset[:3, 3] = kin.rotvec_to_matrix(d[3:6]), d[0:3]
            self.tcp_pose = self.fk(self.q)
        elif cmd in (SERVO_STOP, SPEED_STOP, STOPL, STOPJ):
            self._hold()
        elif cmd == STOP_SCRIPT:
            self._hold()
        if cmd not in (SERVOL, SERVOJ, SPEEDL, SPEEDJ):
            self.event(NAMES.get(cmd, f"cmd{cmd}"), q=[round(v, 5) for v in self.q])
        return cmd != STOP_SCRIPT

    def _script_step(self) -> None:
        """The main loop of ur_rtde's control script, one ``sync()``."""
        cmd = self.in_int[0]
        if cmd in REALTIME:
            if not self._process(cmd):
                self._end_program("ik failed")
                return
            self.out_int[0] = 1
        elif cmd == NO_CMD:
            self.executing = False
            self.out_int[0] = 1
        elif not self.executing:
            self.executing = True
            if not self._process(cmd):
                self._end_program("stopScript" if cmd == STOP_SCRIPT else "error")
                return
            if not self.move_pending_done:
                self.out_int[0] = 2
        elif self.move_pending_done and self.mode == "idle":
            self.move_pending_done = False
            self.out_int[0] = 2

    def _end_program(self, why: str) -> None:
        self.runtime_state = STOPPED
        self.event("program_stopped", why=why)

    def tick(self, dt: float) -> None:
        with self.lock:
            if self.runtime_state == PLAYING:
                self._script_step()
            q_prev = self.q.copy()
            if self.mode in ("servo", "move"):
                vmax = JOINT_SPEED_MAX if self.mode == "servo" else self.move_speed
                delta = self.target_q - self.q
                self.q = self.q + np.clip(delta, -vmax * dt, vmax * dt)
                if self.mode == "move" and np.abs(self.target_q - self.q).max() < 1e-6:
                    self.mode = "idle"
            elif self.mode == "speedl":
                J = kin.jacobian(self.q)
                qd = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), self.velocity)
                self.q = self.q + np.clip(qd, -JOINT_SPEED_MAX, JOINT_SPEED_MAX) * dt
            elif self.mode == "speedj":
                self.q = self.q + np.clip(self.velocity, -JOINT_SPEED_MAX, JOINT_SPEED_MAX) * dt
            self.qd = (self.q - q_prev) / dt
            pose = self.fk(self.q)
            self.tcp_speed = np.concatenate([(pose[:3] - self.tcp_pose[:3]) / dt, kin.jacobian(self.q)[3:] @ self.qd])
            self.tcp_pose = pose
            # gripper: 0..255 at about 150 mm/s over its 85 mm stroke (2F-85 at full speed)
            if self.gripper["ACT"] and self.gripper["GTO"]:
                step = 255 * (150 / 85) * dt * max(self.gripper["SPE"], 1) / 255
                self.gripper_pos += float(np.clip(self.gripper["PRE"] - self.gripper_pos, -step, step))

    # -- what RTDE outputs read ----------------------------------------------------------------
    def value(self, name: str) -> Any:
        if name.startswith("output_int_register_"):
            return self.out_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("output_double_register_"):
            return self.out_double[int(name.rsplit("_", 1)[1])]
        playing = self.runtime_state == PLAYING
        table = {
            "timestamp": time.monotonic() - self.t0,
            "actual_q": list(self.q),
            "target_q": list(self.target_q),
            "actual_qd": list(self.qd),
            "target_qd": list(self.qd),
            "actual_TCP_pose": list(self.tcp_pose),
            "target_TCP_pose": list(self.fk(self.target_q)) if self.mode in ("servo", "move") else list(self.tcp_pose),
            "actual_TCP_speed": list(self.tcp_speed),
            "target_TCP_speed": list(self.tcp_speed),
            "runtime_state": self.runtime_state,
            "robot_mode": ROBOT_MODE_RUNNING,
            "safety_mode": SAFETY_NORMAL,
            "safety_status_bits": 1,
            "robot_status_bits": 1 | (2 if playing else 0),
            "speed_scaling": 1.0,
            "target_speed_fraction": 1.0,
            "joint_mode": [253] * 6,
            "joint_temperatures": [30.0] * 6,
            "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0,
        }
        return table.get(name)


def _zero(rtde_type: str) -> Any:
    fmt = wire.FORMATS[rtde_type]
    if fmt[0].isdigit():
        return [0] * int(fmt[0])
    return 0.0 if fmt == "d" else (False if fmt == "?" else 0)


class Loopback:
    """All four servers on one address, and the tick that moves the arm."""

    def __init__(
        self,
        host: str = "127.0.0.2",
        *,
        events: str | Path | None = None,
        silent: bool = False,
        silent_ports: tuple[int, ...] = (),
        silent_after: int | None = None,
        tick_hz: float = 250.0,
        q0: np.ndarray | None = None,
    ):
        self.host, self.silent, self.tick_hz = host, silent, tick_hz
        self.silent_ports = set(silent_ports)
        self.silent_after = silent_after  # answer this many connections per port, then be silent
        self.arm = Arm(robot.HOME if q0 is None else q0, Path(events) if events else None)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._listeners: list[socket.socket] = []
        self._conns: list[socket.socket] = []

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> Loopback:
        handlers = {
            RTDE_PORT: self._rtde,
            DASHBOARD_PORT: self._dashboard,
            SCRIPT_PORT: self._script,
            GRIPPER_PORT: self._gripper,
        }
        for port, handler in handlers.items():
            srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind((self.host, port))
            srv.listen(8)
            srv.settimeout(0.2)
            self._listeners.append(srv)
            chosen = port in self.silent_ports or (self.silent_after is not None and not self.silent_ports)
            if self.silent_after is not None:  # silent from connection N + 1 on, on the chosen ports
                self._spawn(self._accept, srv, handler, False, self.silent_after if chosen else None)
            else:
                self._spawn(self._accept, srv, handler, self.silent or chosen)
        if not self.silent:
            self._spawn(self._ticker)
        return self

    def stop(self) -> None:
        self._stop.set()
        for s in self._listeners + self._conns:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()
        for t in self._threads:
            t.join(timeout=1.0)

    def __enter__(self) -> Loopback:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def _spawn(self, fn: Any, *args: Any) -> None:
        t = threading.Thread(target=fn, args=args, daemon=True, name=f"loopback-{fn.__name__}")
        t.start()
        self._threads.append(t)

    def _accept(self, srv: socket.socket, handler: Any, silent: bool, answer_first: int | None = None) -> None:
        served = 0
        while not self._stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._conns.append(conn)
            if answer_first is not None:
                silent = served >= answer_first
                served += 1
                if silent:
                    with self.arm.lock:
                        self.arm.event("silent_connection", port=srv.getsockname()[1])
            if not silent:
                self._spawn(self._guard, handler, conn)

    def _guard(self, handler: Any, conn: socket.socket) -> None:
        try:
            handler(conn)
        except (ConnectionError, OSError, struct.error):
            pass
        finally:
            conn.close()

    def _ticker(self) -> None:
        dt = 1.0 / self.tick_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            self.arm.tick(dt)
            nxt += dt
            time.sleep(max(0.0, nxt - time.monotonic()))

    # -- RTDE -------------------------------------------------------------------------------
    def _rtde(self, conn: socket.socket) -> None:
        arm, send_lock = self.arm, threading.Lock()
        outputs: list[str] = []
        out_types: list[str] = []
        recipes: dict[int, tuple[list[str], list[str]]] = {}
        frequency = 125.0
        streaming = threading.Event()

        def send(kind: int, payload: bytes = b"") -> None:
            with send_lock:
                conn.sendall(wire.pack(kind, payload))

        def stream() -> None:
            nxt = time.monotonic()
            while streaming.is_set() and not self._stop.is_set():
                with arm.lock:
                    values = [arm.value(n) for n in outputs]
                values = [_zero(t) if v is None else v for v, t in zip(values, out_types, strict=False)]
                try:
                    send(wire.DATA_PACKAGE, bytes([1]) + wire.pack_values(out_types, values))
                except OSError:
                    return
                nxt += 1.0 / frequency
                time.sleep(max(0.0, nxt - time.monotonic()))

        while not self._stop.is_set():
            kind, payload = wire.recv_package(conn)
            if kind == wire.REQUEST_PROTOCOL_VERSION:
                version = struct.unpack(">H", payload[:2])[0]
                send(kind, bytes([1 if version in (1, 2) else 0]))
            elif kind == wire.GET_URCONTROL_VERSION:
                send(kind, struct.pack(">IIII", *CONTROLLER_VERSION))
            elif kind == wire.SETUP_OUTPUTS:
                frequency = min(max(struct.unpack(">d", payload[:8])[0], 1.0), 500.0)
                outputs = [n for n in payload[8:].decode().split(",") if n]
                types = [wire.var_type(n, direction="output") or "NOT_FOUND" for n in outputs]
                out_types = [t for t in types if t != "NOT_FOUND"]
                send(kind, bytes([1]) + ",".join(types).encode())
            elif kind == wire.SETUP_INPUTS:
                names = [n for n in payload.decode().split(",") if n]
                types = [wire.var_type(n, direction="input") or "NOT_FOUND" for n in names]
                rid = len(recipes) + 1
                recipes[rid] = (names, types)
                send(kind, bytes([rid]) + ",".join(types).encode())
            elif kind == wire.START:
                send(kind, bytes([1]))
                if not streaming.is_set():
                    streaming.set()
                    self._spawn(stream)
            elif kind == wire.PAUSE:
                streaming.clear()
                send(kind, bytes([1]))
            elif kind == wire.DATA_PACKAGE and payload:
                names, types = recipes.get(payload[0], ([], []))
                values = wire.unpack_values(types, payload[1:]) if "NOT_FOUND" not in types else []
                with arm.lock:
                    for n, v in zip(names, values, strict=False):
                        if n.startswith("input_int_register_"):
                            arm.in_int[int(n.rsplit("_", 1)[1])] = int(v)
                        elif n.startswith("input_double_register_"):
                            arm.in_double[int(n.rsplit("_", 1)[1])] = float(v)

    # -- dashboard ------------------------------------------------------------------------------
    def _dashboard(self, conn: socket.socket) -> None:
        conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
        for line in _lines(conn):
            cmd = line.strip()
            low = cmd.lower()
            with self.arm.lock:
                playing = self.arm.runtime_state == PLAYING
            if low == "polyscopeversion":
                answer = POLYSCOPE
            elif low == "get serial number":
                answer = SERIAL
            elif low == "is in remote control":
                answer = "true"
            elif low == "programstate":
                answer = "PLAYING rtde_control" if playing else "STOPPED <unnamed>"
            elif low == "running":
                answer = f"Program running: {'true' if playing else 'false'}"
            elif low == "robotmode":
                answer = "Robotmode: RUNNING"
            elif low == "safetystatus":
                answer = "Safetystatus: NORMAL"
            elif low == "stop":
                self.arm.stop_program("dashboard stop")
                answer = "Stopped"
            elif low == "unlock protective stop":
                answer = "Protective stop releasing"
            elif low == "close safety popup":
                answer = "closing safety popup"
            elif low == "power on":
                answer = "Powering on"
            elif low == "brake release":
                answer = "Brake releasing"
            elif low == "quit":
                conn.sendall(b"Disconnected\n")
                return
            else:
                answer = f"could not understand: '{cmd}'"
            conn.sendall(answer.encode() + b"\n")

    # -- script port: receives the URScript program --------------------------------------------
    def _script(self, conn: socket.socket) -> None:
        buf = b""
        while not self._stop.is_set():
            chunk = conn.recv(65536)
            if not chunk:
                return
            buf += chunk
            text = buf.decode(errors="replace")
            if text.lstrip().startswith("def ") and text.rstrip().endswith("\nend"):
                self.arm.start_program(len(buf))
                buf = b""

    # -- Robotiq URCap socket ---------------------------------------------------------------------
    def _gripper(self, conn: socket.socket) -> None:
        arm = self.arm
        for line in _lines(conn):
            words = line.split()
            if not words:
                continue
            with arm.lock:
                if words[0] == "SET" and len(words) >= 3 and len(words) % 2 == 1:
                    for var, val in zip(words[1::2], words[2::2], strict=False):
                        arm.gripper[var] = int(val)
                        if var == "POS":
                            arm.gripper["PRE"] = int(val)
                        if var == "ACT" and int(val) == 0:
                            arm.gripper["GTO"] = 0
                    arm.event("gripper", **{k: arm.gripper[k] for k in ("ACT", "GTO", "PRE")})
                    answer = "ack"
                elif words[0] == "GET" and len(words) == 2:
                    var = words[1]
                    if var == "POS":
                        val = int(round(arm.gripper_pos))
                    elif var == "STA":
                        val = 3 if arm.gripper["ACT"] else 0
                    elif var == "OBJ":
                        moving = abs(arm.gripper["PRE"] - arm.gripper_pos) > 0.5
                        val = 0 if (moving and arm.gripper["GTO"]) else 3
                    else:
                        val = arm.gripper.get(var, 0)
                    answer = f"{var} {val}"
                else:
                    answer = "?"
            conn.sendall(answer.encode() + b"\n")


def _lines(conn: socket.socket):
    buf = b""
    while True:
        chunk = conn.recv(4096)
        if not chunk:
            return
        buf += chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            yield line.decode(errors="replace")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m ravla_ur5e.rtde.loopback", description=__doc__.split("\n")[0])
    p.add_argument("--host", default="127.0.0.2", help="loopback address to bind (ports are fixed)")
    p.add_argument("--events", default=None, help="append every processed command here, one JSON line each")
    p.add_argument("--silent", action="store_true", help="accept connections and never answer")
    p.add_argument("--silent-port", type=int, action="append", default=[], help="be silent on this port only")
    p.add_argument(
        "--silent-after",
        type=int,
        default=None,
        metavar="N",
        help="answer the first N connections per port (or per --silent-port), be silent on later ones",
    )
    p.add_argument("--tick-hz", type=float, default=250.0, help="control-script / kinematics rate")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    lb = Loopback(
        args.host,
        events=args.events,
        silent=args.silent,
        silent_ports=tuple(args.silent_port),
        silent_after=args.silent_after,
        tick_hz=args.tick_hz,
    ).start()
    print(f"loopback UR controller on {args.host} ready", flush=True)  # the line tests wait for
    parent = os.getppid()
    try:
        while os.getppid() == parent:  # a fixture whose test process died must not outlive it
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    lb.stop()


if __name__ == "__main__":
    main()
