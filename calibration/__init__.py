"""Camera and table calibration for lyrn. ``calibration.load(path)`` reads and validates a calibration
file; this package's top level imports only numpy and json (the runtime depends on it)."""

from calibration.io import DEFAULT_PATH, Calibration, CalibrationError, load, save

__all__ = ["Calibration", "CalibrationError", "DEFAULT_PATH", "load", "save"]
