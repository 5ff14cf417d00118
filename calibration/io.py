"""The calibration file's schema and loader, re-exported from ``lyrn_runtime.calibration_file`` (the
runtime reads the file, so its schema lives there), with the atomic writers of ``lyrn_runtime.atomic``.
"""

from lyrn_runtime.atomic import atomic_write_bytes, atomic_write_text
from lyrn_runtime.calibration_file import (
    DEFAULT_PATH,
    LIMITS,
    SCHEMA_VERSION,
    Calibration,
    CalibrationError,
    CalibrationLimits,
    from_dict,
    load,
    save,
    validate,
)

__all__ = [
    "DEFAULT_PATH",
    "LIMITS",
    "SCHEMA_VERSION",
    "Calibration",
    "CalibrationError",
    "CalibrationLimits",
    "atomic_write_bytes",
    "atomic_write_text",
    "from_dict",
    "load",
    "save",
    "validate",
]
