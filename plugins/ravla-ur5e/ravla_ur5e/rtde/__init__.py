"""The real UR5e through ur_rtde: backend, safety, watchdog, gripper client, loopback controller."""
