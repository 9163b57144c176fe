"""Errors that the CLI turns into a one-line message and a non-zero exit."""


class RideVOError(Exception):
    """A problem with the user's input or environment, stated in one line.

    The message should name the file (or option) and the problem, e.g.
    ``"calibration /x/endoscope_calibration.yaml: missing key 'M1'"``.
    """

    exit_code = 2


class InputError(RideVOError):
    """Bad or missing input data: files, calibration, images."""


class NotAvailableError(RideVOError):
    """A feature that is not built yet, or whose optional dependency is missing."""

    exit_code = 3
