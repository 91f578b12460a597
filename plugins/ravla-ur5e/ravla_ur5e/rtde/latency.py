"""Per-call latency of the rtde backend: ``python -m ravla_ur5e.rtde.latency HOST [N]``.

Connects (no gripper), times N ``tcp()`` reads (one ur_rtde call each) and N ``servo()`` steps
(a read, the safety limits, one servoL) 10 ms apart, with small motions about the start pose,
and prints median and p99 of each. Against the loopback controller this is what moving ur_rtde
into its own process costs a control step; docs/deployment.md has the numbers.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from ravla_ur5e.rtde.arm import ArmOptions, RtdeArm


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    host, n = argv[0], int(argv[1]) if len(argv) > 1 else 300
    arm = RtdeArm(ArmOptions(host=host, rtde_hz=125.0, gripper=False)).connect()
    try:
        reads = []
        for _ in range(n):
            t0 = time.perf_counter()
            arm.tcp()
            reads.append(time.perf_counter() - t0)
        pos, rot = arm.tcp()
        steps = []
        for i in range(n):
            t0 = time.perf_counter()
            arm.servo(pos + [0.0, 0.0, 0.0005 * np.sin(i / 20)], rot)
            steps.append(time.perf_counter() - t0)
            time.sleep(0.01)
    finally:
        arm.close()
    for name, t in (("tcp()   (one ur_rtde call)", reads), ("servo() (tcp + servoL)    ", steps)):
        print(f"{name}: median {np.median(t) * 1e3:.2f} ms, p99 {np.quantile(t, 0.99) * 1e3:.2f} ms ({n} calls)")


if __name__ == "__main__":
    main()
