"""The project's exception type."""


class MangoError(Exception):
    """A problem with the user's input or environment, with a message that says what to do.

    The CLI prints the message on one line and exits non-zero; library callers can catch it.
    """


def one_line(exc: BaseException) -> str:
    """Another library's exception as one line of a MangoError: its message with the whitespace runs (newlines
    included) folded to spaces, or its type's name when it has no message."""
    return " ".join(str(exc).split()) or type(exc).__name__
