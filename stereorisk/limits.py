"""Process limits that bound what an untrusted file may make this process do: the address space
a block may use (a legacy checkpoint's storage headers, an ONNX graph's run). A basic module: the
checkpoint reader (``nn``) and the runtime both use it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def address_space_at_most(extra: int) -> Iterator[None]:
    """Lower this process's soft address-space limit to its current size + ``extra`` bytes for
    the block (Linux; a no-op where the size cannot be read). The soft limit is restored after:
    a process may raise it again up to the hard limit. What a file declares is then bounded by
    what it may allocate: a legacy checkpoint's storage headers, an ONNX graph's run."""
    try:
        import resource  # POSIX only: elsewhere the block runs without the cap

        vm = next(int(line.split()[1]) * 1024 for line in open("/proc/self/status") if line.startswith("VmSize:"))
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    except (ImportError, OSError, StopIteration, ValueError):
        yield
        return
    cap = vm + extra
    if hard != resource.RLIM_INFINITY:
        cap = min(cap, hard)
    if soft != resource.RLIM_INFINITY:
        cap = min(cap, soft)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
