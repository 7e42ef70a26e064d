"""Test-wide settings: Taichi in float64 on the CPU, localhost-only ROS discovery."""

import os

# Before anything imports the simulator: gradients are checked in float64.
os.environ.setdefault("DIFFSKILL_PRECISION", "f64")
os.environ.setdefault("DIFFSKILL_ARCH", "cpu")
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
