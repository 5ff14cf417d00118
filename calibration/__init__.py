"""Camera and table calibration for lyrn: the board, the capture and the solve. The calibration file's
schema and loader live in ``lyrn_runtime.calibration_file`` (the runtime reads the file) and are
re-exported here: ``calibration.load(path)`` reads and validates a calibration file."""

from lyrn_runtime.calibration_file import DEFAULT_PATH, Calibration, CalibrationError, load, save

__all__ = ["Calibration", "CalibrationError", "DEFAULT_PATH", "load", "save"]
