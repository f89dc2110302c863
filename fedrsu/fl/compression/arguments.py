"""Parsing a codec's ``name:argument`` in a spec, with errors that name the option and the accepted values."""
from __future__ import annotations


def spec_error(option: str, message: str, arg: str) -> ValueError:
    return ValueError(f"{option}: {message}, got '{arg}'")


def whole_number(arg: str, option: str, what: str, low: int, high: int) -> int:
    """``arg`` as an integer in ``[low, high]``; a ``ValueError`` naming ``option`` and ``what`` otherwise."""
    try:
        value = int(arg)
    except ValueError:
        raise spec_error(option, f"{what} must be a whole number in [{low}, {high}]", arg) from None
    if not low <= value <= high:
        raise spec_error(option, f"{what} must be a whole number in [{low}, {high}]", arg)
    return value
