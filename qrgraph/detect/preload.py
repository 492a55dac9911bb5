"""What the detection workers' fork server imports once: the detector and its compiled kernels.

With more than one worker, :func:`qrgraph.detect.detector.detect_recording` and
:func:`~qrgraph.detect.detector.detect_images` fork their workers from one server process
(``multiprocessing``'s ``forkserver``) that imports this module first, so that each worker
starts with the imports done and numba's kernels loaded from its cache, instead of spending
about a second of CPU on them itself.
"""

from __future__ import annotations

from qrgraph.detect import detector
from qrgraph.detect.corners import load_kernels
from qrgraph.io import ros

__all__ = ["detector", "ros"]

load_kernels()
