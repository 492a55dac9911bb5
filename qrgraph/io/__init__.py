"""Recordings in (MCAP, rosbag2) and files out (TUM, map JSON, MCAP)."""
