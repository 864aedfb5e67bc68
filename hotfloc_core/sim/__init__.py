"""Synthetic forest / urban LiDAR simulator (issue 3). Entry points: ``generate`` (writes a run
directory) and ``simulate`` (in memory); presets in ``presets.py``."""

from hotfloc_core.sim.generate import SimResult, generate, simulate
from hotfloc_core.sim.presets import PRESET_NAMES, get_preset

__all__ = ['PRESET_NAMES', 'SimResult', 'generate', 'get_preset', 'simulate']
