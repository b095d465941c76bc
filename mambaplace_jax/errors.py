"""Errors the user can fix: the CLI and train.py print them as one line and exit with code 2."""


class UserError(Exception):
    """Bad arguments, data, config or work dir; the message says what to do."""
