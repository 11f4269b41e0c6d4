"""Progress bars that suit where they are written."""

from __future__ import annotations

import sys

from tqdm.auto import tqdm

__all__ = ["progress_bar"]


class _Bar(tqdm):
    """tqdm, except that a new postfix waits for the next timed redraw where redraws are rationed."""

    def set_postfix(self, ordered_dict=None, refresh=None, **kwargs):
        refresh = getattr(self, "mininterval", 0) < 1 if refresh is None else refresh  # disabled: no interval
        super().set_postfix(ordered_dict, refresh=refresh, **kwargs)


def progress_bar(iterable=None, **kwargs) -> tqdm:
    """A tqdm bar that redraws every 0.1 s on a terminal and every 30 s into a log file, where each
    redraw is another line of carriage-return output (a new postfix, too, waits for the next one).

    Examples:
        >>> sum(progress_bar(range(3), disable=True))
        3
    """
    stream = kwargs.get("file") or sys.stderr
    interactive = hasattr(stream, "isatty") and stream.isatty()
    kwargs.setdefault("mininterval", 0.1 if interactive else 30.0)
    return _Bar(iterable, **kwargs)
