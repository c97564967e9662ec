"""The one error type a user sees: it names the problem and what to do about it."""


class UserError(Exception):
    """Bad input or state a user can fix. The CLI prints its message (no traceback) and exits 2."""
