"""The exception type that bad input raises, and the one a job stopped on request raises; warnings kept quiet
from any thread."""

import contextlib
import threading
import warnings


class ShapeMaskError(Exception):
    """Bad input or a missing resource, with a message a user can act on.

    The CLI prints the message and exits non-zero; the app shows it and keeps the
    user's work.
    """


class Cancelled(Exception):
    """A long job stopped because its caller asked it to (``should_stop``): not an error to show."""


#: held by :func:`quiet_warnings`: ``warnings.catch_warnings`` swaps the process's one filter list, so two
#: threads inside it at once (the app's worker reading an image while the paper layout's weights load beside
#: it) restore each other's lists, and one thread's "ignore" outlives its block
_WARNINGS_LOCK = threading.RLock()


@contextlib.contextmanager
def quiet_warnings(*categories: type[Warning]):
    """Ignore warnings of ``categories`` (all of them if none is named) inside the block, and only there, from
    whichever thread: the blocks of two threads run one after the other."""
    with _WARNINGS_LOCK, warnings.catch_warnings():
        for category in categories or (Warning,):
            warnings.simplefilter("ignore", category)
        yield
