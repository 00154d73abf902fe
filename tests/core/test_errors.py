"""quiet_warnings: a warnings filter that holds inside its block only, whichever threads use it at once."""

from __future__ import annotations

import threading
import time
import warnings

from shapemask_studio.core.errors import quiet_warnings


def test_two_threads_quieting_warnings_at_once_leave_the_filters_as_they_were():
    before = list(warnings.filters)
    start = threading.Barrier(2)

    def quiet(category):
        start.wait()
        for _ in range(40):
            with quiet_warnings(category):
                time.sleep(0.001)  # (another thread enters meanwhile: catch_warnings alone leaks one's filter)

    threads = [threading.Thread(target=quiet, args=(c,)) for c in (DeprecationWarning, UserWarning)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert warnings.filters == before


def test_inside_the_block_the_named_warnings_are_ignored_and_others_are_not():
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with quiet_warnings(DeprecationWarning):
            warnings.warn("old", DeprecationWarning)
            warnings.warn("shown", UserWarning)
        warnings.warn("after", DeprecationWarning)
    assert [str(w.message) for w in seen] == ["shown", "after"]
