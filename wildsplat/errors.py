"""User-facing errors: the CLI prints these as one line and exits non-zero."""

from __future__ import annotations


class WildsplatError(Exception):
    """Bad input or an unusable intermediate result, explained in one sentence."""


class ResultKept(WildsplatError):
    """A failure that leaves a result to inspect (a model that failed the pose check): the run
    folder keeps what was written, even in a folder the command created."""


def check_range(
    option: str, value: float | None, low: float | None = None, high: float | None = None, low_open: bool = False
) -> None:
    """Raise a one-line error naming ``option`` (as on the command line) when ``value`` is out of
    ``[low, high]`` (``(low, high]`` with ``low_open``); None passes (an unset option)."""
    if value is None:
        return
    flag = "--" + option.replace("_", "-")
    if low is not None and (value <= low if low_open else value < low):
        raise WildsplatError(f"{flag} must be {'above' if low_open else 'at least'} {low:g}, not {value:g}")
    if high is not None and value > high:
        raise WildsplatError(f"{flag} must be at most {high:g}, not {value:g}")
