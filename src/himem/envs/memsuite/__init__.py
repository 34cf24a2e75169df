"""The memory suite: a MuJoCo table-top family mirroring RMBench's task structure (see docs/suite.md).

``scene`` builds the MJCF, ``tasks`` holds the rules of every task, ``core`` the kinematic world and
the gymnasium environment (it imports mujoco; the other two do not).
"""
