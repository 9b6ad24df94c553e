"""``stereorisk``: the command-line entry point.

``main()`` maps the errors a user can cause to one line and a non-zero exit code; anything else is
a bug and shows its traceback (always, or for user errors too with ``STEREORISK_DEBUG=1``).
"""

from __future__ import annotations

import os
import sys

import typer
from rich.console import Console
from rich.table import Table

import stereorisk

app = typer.Typer(
    name="stereorisk",
    help=(
        "Stereo Risk (ICML 2024): deep stereo matching with continuous L1-risk minimisation.\n\n"
        "Train the network, evaluate it on the benchmarks, export it to ONNX / TorchScript and "
        "run it on a GPU or CPU."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit code 1."""


def _version(value: bool) -> None:
    if value:
        console.print(f"stereorisk {stereorisk.__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
) -> None:
    """Stereo Risk command line."""


@app.command()
def models() -> None:
    """List the model presets with their parameter counts and hypothesis settings.

    Example: stereorisk models
    """
    table = Table(title="Stereo Risk presets")
    for col in ("preset", "parameters", "max disp (px)", "coarse hyp.", "refined hyp.", "hourglasses"):
        table.add_column(col, justify="right" if col != "preset" else "left")
    for name, cfg in stereorisk.PRESETS.items():
        n = sum(p.numel() for p in stereorisk.model_from_config(cfg).parameters())
        table.add_row(
            name, f"{n:,}", f"{cfg.max_disp:g}", str(cfg.coarse_hypotheses), str(cfg.fine_hypotheses),
            f"{cfg.coarse_hourglasses}+{cfg.fine_hourglasses}",
        )
    console.print(table)


def main() -> None:
    """Console-script entry point."""
    debug = os.environ.get("STEREORISK_DEBUG", "") not in ("", "0")
    try:
        app()
    except UserError as exc:
        if debug:
            raise
        err_console.print(f"[bold red]error:[/] {exc}  (set STEREORISK_DEBUG=1 for a traceback)")
        sys.exit(1)
    except KeyboardInterrupt:
        err_console.print("interrupted")
        sys.exit(130)


if __name__ == "__main__":
    main()
