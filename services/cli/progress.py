"""The progress bar of long runs at a terminal (simulate, offline replay, replay onto the bus)."""

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

Step = Callable[[], None]


@contextmanager
def progress_bar(count: Callable[[], int], *, unit: str, desc: str, minimum: int) -> Iterator[Step | None]:
    """A callback advancing a tqdm bar on stderr by one ``unit``, or None.

    None when stderr is not a terminal (``count`` is then not called: it may read a whole
    file) or the run has fewer than ``minimum`` steps. The bar is closed on leaving.
    """
    if not sys.stderr.isatty():
        yield None
        return
    total = count()
    if total < minimum:
        yield None
        return
    from tqdm import tqdm

    bar = tqdm(total=total, unit=unit, file=sys.stderr, desc=desc)

    def step() -> None:
        bar.update(1)

    try:
        yield step
    finally:
        bar.close()
