"""The Python API behind the commands: each function works in memory and returns typed records."""
