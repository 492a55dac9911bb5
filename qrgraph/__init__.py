"""qrgraph: offline batch estimation from QR-code landmarks in ROS 2 recordings."""

from __future__ import annotations

__version__ = "0.1.0"
