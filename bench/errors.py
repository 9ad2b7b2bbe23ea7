"""A user's mistake, for every bench/ script: one `error:` line on stderr and exit status 2, never a traceback."""

import sys


class UserError(Exception):
    """A mistake in the flags or the input: one line on stderr, exit status 2."""


def exit_with(main) -> None:
    """sys.exit(main()), a UserError raised in it printed as one `error:` line, exit status 2."""
    try:
        sys.exit(main())
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
