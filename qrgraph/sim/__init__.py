"""Simulator: a scene and a renderer make recordings with known ground truth.

:func:`qrgraph.sim.session.simulate` turns a :class:`qrgraph.sim.scenarios.Scenario` (see
:data:`qrgraph.sim.scenarios.SCENARIOS`) into ``session.mcap`` plus ``truth/`` files, so
that every later stage can be measured against the truth.
"""

from __future__ import annotations
