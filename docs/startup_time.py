"""``stereorisk --help`` start-up time of two trees in one run (issue 52: the redesign must not slow it).

Usage: python docs/startup_time.py [REF] [RUNS]   (REF: a git revision, default HEAD; RUNS: default 15)

Each tree is staged as it installs (``stereorisk/`` with ``cli/`` and ``export/`` inside) and run as
``python -m stereorisk.cli.app --help`` in a fresh process, the two alternating so that a noisy,
shared machine slows both alike; prints each median and their ratio (working tree / REF).
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import sysconfig
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def stage(source: Path, into: Path) -> Path:
    skip = shutil.ignore_patterns("__pycache__", "*.onnx", "*.pt")
    shutil.copytree(source / "stereorisk", into / "stereorisk", ignore=skip)
    for name in ("cli", "export"):
        shutil.copytree(source / name, into / "stereorisk" / name, ignore=skip)
    return into


def seconds(tree: Path) -> float:
    # -S: no site hooks, so the editable install's finder cannot map `stereorisk` to the checkout;
    # the staged tree comes first and the environment's packages after it
    env = {**os.environ, "PYTHONPATH": os.pathsep.join((str(tree), sysconfig.get_paths()["purelib"])), "COLUMNS": "100"}
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-S", "-m", "stereorisk.cli.app", "--help"], env=env, cwd=tree, check=True,
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main(ref: str = "HEAD", runs: int = 15) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        old_src = Path(tmp) / "src"
        subprocess.run(["git", "worktree", "add", "--detach", str(old_src), ref], cwd=ROOT, check=True,
                       capture_output=True)
        try:
            old, new = stage(old_src, Path(tmp) / "old"), stage(ROOT, Path(tmp) / "new")
            seconds(old), seconds(new)  # warm the file cache
            times: dict[str, list[float]] = {"ref": [], "tree": []}
            for i in range(runs):  # alternating, and which goes first alternates too
                for name in (("ref", "tree") if i % 2 == 0 else ("tree", "ref")):
                    times[name].append(seconds(old if name == "ref" else new))
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(old_src)], cwd=ROOT, check=False)
    a, b = statistics.median(times["ref"]), statistics.median(times["tree"])
    print(f"stereorisk --help: {ref} {a * 1000:.0f} ms, working tree {b * 1000:.0f} ms (medians of {runs}); "
          f"ratio {b / a:.3f}")


if __name__ == "__main__":
    main(*(sys.argv[1:2] or ["HEAD"]), *(int(x) for x in sys.argv[2:3]))
