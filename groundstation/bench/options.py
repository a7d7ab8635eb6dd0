"""Argument types shared by the benches and the command line."""

from __future__ import annotations

import argparse
import math


def positive_float(text: str) -> float:
    """An argparse type: a positive, finite number, refused by name otherwise."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text!r}")
    return value
