"""``stereorisk``: the command-line entry point.

One module per command group (``train``, ``synthetic``, ``infer``, ``submit``, ``evaluate``, ``calibrate``,
``export``, ``doctor``); each command is a thin layer over a library call and imports what it needs when it
runs, so ``stereorisk --help`` starts without torch or onnxruntime. ``main()`` maps the errors a user
can cause (every :class:`~stereorisk.errors.StereoRiskError`, and the file system's) to one line and exit
code 1; anything else is a bug in stereorisk: one line saying so and how to report it, exit code 70
(``STEREORISK_DEBUG=1`` shows the traceback of either).
"""

from __future__ import annotations

import os
import signal
import sys
import threading

import typer

import stereorisk

from . import calibrate, doctor, evaluate, export, infer, submit, synthetic, train  # noqa: F401  (registers the commands)
from stereorisk.errors import StereoRiskError, one_line

from .common import FLAG, UserError, app, console, err_console, escape_controls, print_error, remove_created_dirs

__all__ = ["UserError", "app", "main"]


def _version(value: bool) -> None:
    if value:
        console.print(f"stereorisk {stereorisk.__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", metavar=FLAG, callback=_version, is_eager=True, help="Print the version and exit."),
) -> None:
    """Stereo Risk command line."""


BARE_FLAGS = {"--ray": "local", "--rerun": "viewer"}  # an option given without its value means this one


def _bare_ray_flag(argv: list[str]) -> None:
    """``infer ... --ray`` with no address (last, or before another option) means ``--ray local``,
    ``--rerun`` alone ``--rerun viewer`` (the viewer on localhost): click has no options whose
    value may be left out."""
    for i, arg in enumerate(argv):
        if arg in BARE_FLAGS and (i + 1 == len(argv) or argv[i + 1].startswith("-")):
            argv[i] = f"{arg}={BARE_FLAGS[arg]}"


def _run_app():
    """The typer app; a command that fails (an exception or a non-zero code) removes the empty output
    folders it created (:func:`~stereorisk.cli.common.remove_created_dirs`)."""
    try:
        code = app(standalone_mode=False)
    except BaseException:
        remove_created_dirs()
        raise
    if code not in (0, None):
        remove_created_dirs()
    return code


def main() -> None:
    """Console-script entry point.

    Exit codes: 0 success; 1 a problem with the input, the files or the device, printed as one line
    (``STEREORISK_DEBUG=1`` shows the traceback); 2 a command line that does not parse (unknown
    option or choice, wrong type, out-of-range number; click prints the usage); 70 a bug in
    stereorisk (an exception the library did not raise on purpose: one line says how to report it); 130 interrupted
    (Ctrl-C) or 143 terminated (SIGTERM), after cleaning up: no half-written file is left, training writes a
    resumable checkpoint.
    """
    debug = os.environ.get("STEREORISK_DEBUG", "") not in ("", "0")
    for stream in (sys.stdout, sys.stderr):  # a file name that is not UTF-8 prints escaped, never crashes
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
    terminated = []

    def on_sigterm(signum, frame):  # SIGTERM cleans up like Ctrl-C (temporary files, resumable checkpoint)
        terminated.append(signum)
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_sigterm)
    _bare_ray_flag(sys.argv)
    try:
        code = _run_app()  # typer returns 130 itself after a KeyboardInterrupt
    except StereoRiskError as exc:  # the library's own errors (UserError is one): their message says what to do
        if debug:
            raise
        print_error(one_line(exc, limit=2000))
        sys.exit(1)
    except typer.TyperException as exc:  # usage errors: click's message and usage line, exit 2
        if isinstance(getattr(exc, "message", None), str):  # it may quote a file name the user passed
            exc.message = escape_controls(exc.message)
        show = getattr(exc, "show", None)
        if show is not None:
            show()
        else:
            err_console.print(f"error: {exc}")
        sys.exit(getattr(exc, "exit_code", 2))
    except KeyboardInterrupt:
        code = 130
    except OSError as exc:  # an unexpected file-system failure (disk full, permissions): one line too
        if debug:
            raise
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        print_error(f"{exc.strerror or exc}{where}; check free space and permissions")
        sys.exit(1)
    except MemoryError:
        if debug:
            raise
        print_error("out of memory; pass smaller images (--scale), fewer pairs at once or a machine with more memory")
        sys.exit(1)
    except Exception as exc:  # not raised on purpose: a bug, said as one
        if debug:
            raise
        print_error(f"internal error, a bug in stereorisk {stereorisk.__version__}: {type(exc).__name__}: {one_line(exc)}; "
                    "rerun with STEREORISK_DEBUG=1 and report the command and its traceback as an issue of the stereorisk project", debug_hint=False)
        sys.exit(70)
    if code == 130:
        err_console.print(f"{'terminated' if terminated else 'interrupted'}; nothing half-written was left behind")
        code = 143 if terminated else 130
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
