"""Periodic work keyed by environment steps: ``Every(1000, step).due(step)``."""

from __future__ import annotations


def next_multiple(step: int, every: int) -> int:
    """The first multiple of ``every`` strictly after ``step``."""
    return (step // every + 1) * every


class Every:
    """Due once each time ``step`` passes a multiple of ``every`` (never when ``every`` is None).

    Started at ``step`` (0, or the step a resumed run continues from), so a resumed run keeps the
    grid of the original one: with ``every=4000`` and a resume at 6000 the next one is due at 8000.
    Steps may jump by more than one (K sub-environments count K steps per vector step): one call
    past several multiples is due once.
    """

    def __init__(self, every: int | None, step: int = 0):
        self.every = every
        self.next = None if every is None else next_multiple(step, every)

    def due(self, step: int) -> bool:
        if self.next is None or step < self.next:
            return False
        self.next = next_multiple(step, self.every)
        return True
