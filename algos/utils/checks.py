"""A user's mistake: UserError (one `error:` line, exit status 2) and the checks of the flags."""

import math


class UserError(Exception):
    """A mistake in the input: reported as one line, exit status 2, no traceback."""


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def at_least_one(args, *names):
    """Each of these integer flags is 1 or more."""
    for name in names:
        if getattr(args, name) < 1:
            raise UserError(f"{_flag(name)} must be at least 1, got {getattr(args, name)}")


def not_negative(args, *names):
    """Each of these flags is 0 or more (and a number)."""
    for name in names:
        value = getattr(args, name)
        if not value >= 0:
            raise UserError(f"{_flag(name)} must not be negative, got {value}")


def positive(args, *names):
    """Each of these flags is above 0."""
    for name in names:
        if not getattr(args, name) > 0:
            raise UserError(f"{_flag(name)} must be positive, got {getattr(args, name)}")


def finite_not_negative(args, *names):
    """Each of these flags is a finite number, 0 or more (the noise scales)."""
    for name in names:
        value = getattr(args, name)
        if not (math.isfinite(value) and value >= 0):
            raise UserError(f"{_flag(name)} must be a finite number >= 0, got {value}")


def check_discount(args):
    """--gamma in [0, 1] and --tau (the polyak coefficient) in (0, 1]: every script has both."""
    if not 0.0 <= args.gamma <= 1.0:
        raise UserError(f"--gamma must lie in [0, 1], got {args.gamma}")
    if not 0.0 < args.tau <= 1.0:
        raise UserError(f"--tau must lie in (0, 1], got {args.tau}")
