"""Errors the core raises for bad input, each with a machine-readable code.

The service maps :class:`InputError` to a 4xx ``application/problem+json`` body and a
worker maps it to a failed job with the message as the reason; the command line
prints the message and exits with status 2.
"""

from __future__ import annotations


class VolsegError(Exception):
    """Base class of every error volseg raises on purpose."""

    code = "volseg_error"

    def __init__(self, message: str, *, code: str | None = None, where: str | None = None):
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code
        self.where = where

    def to_dict(self) -> dict:
        d = {"code": self.code, "detail": self.message}
        if self.where:
            d["where"] = self.where
        return d


class InputError(VolsegError):
    """The input cloud cannot be used (malformed file, NaN, too few points, ...)."""

    code = "invalid_input"


class ParseError(InputError):
    """The file cannot be parsed in the format it claims or that was guessed."""

    code = "parse_error"


class UnsupportedFormat(InputError):
    code = "unsupported_format"


class DegenerateInput(InputError):
    """Points collinear, coplanar, or too few of them."""

    code = "degenerate_input"


class LimitExceeded(VolsegError):
    """A configured limit (points, grid nodes, memory) would be exceeded."""

    code = "limit_exceeded"


class NumericalError(VolsegError):
    """The numerics failed in a way the input explains (e.g. Ω is empty)."""

    code = "numerical_error"
