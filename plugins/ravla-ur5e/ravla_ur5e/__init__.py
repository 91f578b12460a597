"""UR5e for ravla: a MuJoCo twin of the arm (backend ``sim``) and the real arm (backend ``rtde``).

Both backends share one action and observation spec (see ``ravla_ur5e.embodiment``), so a policy
trained in the twin sends the same actions to the real arm.
"""

__version__ = "0.1.0"
