"""Stage progress as tqdm bars, report lines through the ``disco`` logger.

The Rust stages open a progress span per long loop (training updates, rollouts); the
extension forwards them here. With tqdm installed each span is a bar (``tqdm.auto``: a
widget in a notebook, text in a terminal); without it progress is dropped. The lines the
command line prints (a stage's summary) go to ``logging.getLogger("disco")`` at INFO.
"""

from __future__ import annotations

import contextlib
import logging
from typing import Iterator

from . import _disco

log = logging.getLogger("disco")

try:
    from tqdm.auto import tqdm
except ImportError:  # progress bars are optional
    tqdm = None


class _Bars:
    """The observer the extension calls: ``(kind, span id, *values)``."""

    def __init__(self, show_bars: bool):
        self.show_bars = show_bars and tqdm is not None
        self.bars: dict[int, object] = {}

    def __call__(self, kind: str, span: int | None, *values) -> None:
        if kind == "say":
            log.info(values[0])
        elif not self.show_bars:
            return
        elif kind == "open":
            total, unit = values
            self.bars[span] = tqdm(total=total, unit=unit or "it", dynamic_ncols=True, leave=False)
        elif kind == "pos" and span in self.bars:
            bar = self.bars[span]
            bar.update(values[0] - bar.n)
        elif kind == "message" and span in self.bars:
            self.bars[span].set_postfix_str(values[0], refresh=False)
        elif kind == "close" and span in self.bars:
            self.bars.pop(span).close()


@contextlib.contextmanager
def reporting(show_bars: bool = True) -> Iterator[None]:
    """Shows the stages run inside as bars (if ``show_bars`` and tqdm is installed) and
    their report lines through the ``disco`` logger."""
    bars = _Bars(show_bars)
    _disco.set_observer(bars)
    try:
        yield
    finally:
        _disco.set_observer(None)
        for bar in bars.bars.values():
            bar.close()
