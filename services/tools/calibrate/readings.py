"""The readings a calibration fits: the friction readings of a campaign file.

The file is read by the campaign importer (``services.tools.measurements_file``, the reader of
``lubtwin measurements import``: CSV or Parquet, ``time`` ISO 8601 with its UTC offset, every
problem named by file, spreadsheet row and column, nothing half-read), checked against the
line (known track, place on it). A calibration fits friction coefficients: the file's
friction readings (gauge face and top of rail) are kept; inspections and energy readings
are counted and left out (a film class or a seen/not-seen finding is a step, not a value a
least-squares fit can follow; energy readings have no residual yet).
"""

import logging
from dataclasses import dataclass
from pathlib import Path

from schemas.measurements import FrictionReading
from services.tools.measurements_file import MeasurementFileError, read_measurement_rows
from twin.line_model import LineModel

log = logging.getLogger(__name__)


class ReadingsError(ValueError):
    """A readings file that cannot be used; the message names file, row and column."""


@dataclass(frozen=True)
class Readings:
    """The friction readings of a file (in file order), and how many other rows it had."""

    friction: list[FrictionReading]
    other: int


def read_readings(path: Path, line: LineModel) -> Readings:
    """The friction readings of a campaign file, checked against ``line`` (module docs)."""
    try:
        rows = read_measurement_rows(Path(path), line=line)
    except MeasurementFileError as exc:
        raise ReadingsError(str(exc)) from None
    friction = [row.event for row in rows if isinstance(row.event, FrictionReading)]
    other = len(rows) - len(friction)
    if not friction:
        raise ReadingsError(
            f"{path}: no friction readings among its {len(rows)} rows; a calibration fits "
            "measured mu (rows of kind friction: mu, sigma, interface, rail, chainage_m)"
        )
    if other:
        log.warning("%s: %d inspection or energy rows left out of the fit", path, other)
    return Readings(friction, other)
