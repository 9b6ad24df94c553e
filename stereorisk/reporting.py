"""How a long library call talks while it runs, without printing: a :class:`Reporter` (the command
line's prints lines and draws a progress bar; :class:`Quiet` drops everything, for library use).

Imports nothing from the package, so every layer may take one.
"""

from __future__ import annotations

from typing import Protocol


class Reporter(Protocol):
    """Where a run's interim lines go: ``info`` (what was read or chosen), ``warn`` (a problem the
    run goes on with), ``progress(done, total)`` (pairs; ``total`` None while a Ray run counts)."""

    def info(self, line: str) -> None: ...

    def warn(self, line: str) -> None: ...

    def progress(self, done: int, total: int | None) -> None: ...


class Quiet:
    """A :class:`Reporter` that drops everything (library use)."""

    def info(self, line: str) -> None:
        pass

    def warn(self, line: str) -> None:
        pass

    def progress(self, done: int, total: int | None) -> None:
        pass


__all__ = ["Quiet", "Reporter"]
