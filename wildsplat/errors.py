"""User-facing errors: the CLI prints these as one line and exits non-zero."""


class WildsplatError(Exception):
    """Bad input or an unusable intermediate result, explained in one sentence."""
