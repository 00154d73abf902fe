"""The exception type that bad input raises, and the one a job stopped on request raises."""


class ShapeMaskError(Exception):
    """Bad input or a missing resource, with a message a user can act on.

    The CLI prints the message and exits non-zero; the app shows it and keeps the
    user's work.
    """


class Cancelled(Exception):
    """A long job stopped because its caller asked it to (``should_stop``): not an error to show."""
