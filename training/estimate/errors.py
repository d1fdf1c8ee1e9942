"""The one error of estimation (kept apart so the command's --help imports no model code)."""


class EstimateError(Exception):
    """Estimation cannot start or go on; the message names the file, field or device."""
