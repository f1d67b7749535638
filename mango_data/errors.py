"""The project's exception type."""


class MangoError(Exception):
    """A problem with the user's input or environment, with a message that says what to do.

    The CLI prints the message on one line and exits non-zero; library callers can catch it.
    """
