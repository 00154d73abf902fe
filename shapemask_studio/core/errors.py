"""The one exception type that bad input raises."""


class ShapeMaskError(Exception):
    """Bad input or a missing resource, with a message a user can act on.

    The CLI prints the message and exits non-zero; the app shows it and keeps the
    user's work.
    """
