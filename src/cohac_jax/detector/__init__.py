"""The context detector: one forward model per discovered mode, scoring each window of transitions to say which mode
the agent is in, and spawning a module when none explains the window.

`config` (its settings, light: no tracker code), `tracker` (the thesis's detector), `action` (the action-response
spawn test), `cusum` (the CUSUM change detector), `slots` (one module's slice of the stacked state).
"""

from cohac_jax.detector.config import DetectorConfig
from cohac_jax.detector.cusum import CusumDetector
from cohac_jax.detector.tracker import Detector

__all__ = ["CusumDetector", "Detector", "DetectorConfig"]
