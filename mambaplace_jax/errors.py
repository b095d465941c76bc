"""Errors the user can fix: the CLI and train.py print them as one line and exit with code 2."""


class UserError(Exception):
    """Bad arguments, data, config or work dir; the message says what to do."""


def one_line(error: BaseException) -> str:
    """The message on one line (some library messages span several)."""
    return " ".join(str(error).split())
