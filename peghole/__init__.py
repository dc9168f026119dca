"""peghole: vision-guided robotic peg-in-hole assembly.

Heavy libraries (open3d, mujoco, pinocchio, torch) are imported lazily by the modules that
need them, never here.
"""

__version__ = "0.1.0"
