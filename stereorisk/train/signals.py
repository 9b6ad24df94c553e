"""How a training run meets SIGINT and SIGTERM: its data workers ignore them, and the interrupt's
checkpoint is written whole.

A signal to the whole process group (Ctrl-C in a terminal, a scheduler's SIGTERM to a job, as Slurm
sends at preemption, ``kill -- -PGID``) reaches the data workers too; one that ended before the
trainer's own handler ran made the run fail on the worker's death (the loader's "worker killed by
signal", or "Connection reset by peer") instead of writing its resumable checkpoint. The trainer
stops its workers itself, and they exit when it dies.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def ignore_stop_signals(_worker_id: int) -> None:
    """A data worker's ``worker_init_fn``: SIGINT and SIGTERM are ignored in it."""
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM that arrive inside the block wait until it ends, then are delivered to the
    handlers that were in place (the CLI's SIGTERM handler tells a termination from Ctrl-C). Only
    in the main thread: elsewhere signals are not ours to handle."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[int] = []
    before = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    for s in before:
        signal.signal(s, lambda signum, _frame: held.append(signum))
    try:
        yield
    finally:
        for s, handler in before.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)  # None: a handler not set from Python
        for s in held:
            signal.raise_signal(s)
