"""What every command shares: the typer app, the consoles, one-line user errors and argument helpers."""

from __future__ import annotations

import inspect
import math
import os
import sys
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from rich.console import Console

from stereorisk.errors import StereoRiskError
from stereorisk.runtime import DEVICES
from stereorisk.config import HEADS, KERNELS  # no torch: --help stays fast

from .flags import as_flags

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
# Piped output (a log, CI, `| tee`) has no terminal width: rich would cut tables at 80 columns and
# numbers would read "0.00..."; a wide virtual width keeps every column (COLUMNS still wins).
_WIDTH = None if sys.stdout.isatty() or os.environ.get("COLUMNS") else 200
# markup/emoji off: what is printed holds user text (paths, messages naming files), and rich would
# read "[red]" or "[/]" in a path as markup (eating it, or failing on it) and ":x:" as an emoji;
# styled pieces are built as rich Text instead.
_BIDI = {chr(c) for c in (*range(0x202A, 0x202F), *range(0x2066, 0x206A))}


def escape_controls(text: str) -> str:
    """``text`` with every control character (C0 including newline, DEL, C1) and bidirectional
    override written as an escape (``\\x1b``, ``\\n``, ``\\u202e``): a file or zip-member name
    holding ESC sequences or newlines must not clear the screen, set the title or forge a
    ``wrote ...`` / ``error:`` line."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() and c not in _BIDI else c.encode("unicode_escape").decode("ascii") for c in text)


class _Console(Console):
    """A rich Console that renders every string it is given through :func:`escape_controls`
    (table cells too: rich renders them with ``render_str``) and :func:`~cli.flags.as_flags` (the
    library's messages name parameters; the terminal shows their flags); rich's own styling is
    unaffected."""

    def render_str(self, text: str, **kwargs):
        return super().render_str(escape_controls(as_flags(text)), **kwargs)


console = _Console(width=_WIDTH, markup=False, emoji=False)
err_console = _Console(stderr=True, soft_wrap=True, markup=False, emoji=False)  # one-line errors stay one line


def styled(text: str, style: str):
    """``text`` in a rich ``style`` (the consoles interpret no markup)."""
    from rich.text import Text

    return Text(escape_controls(as_flags(text)), style=style)


def print_error(message: str, debug_hint: bool = True) -> None:
    """The one error line: ``error: MESSAGE  (set STEREORISK_DEBUG=1 ...)`` on stderr."""
    from rich.text import Text

    hint = "  (set STEREORISK_DEBUG=1 for a traceback)" if debug_hint else ""
    err_console.print(Text.assemble(("error:", "bold red"), f" {escape_controls(as_flags(message))}{hint}"))


class UserError(StereoRiskError):
    """A problem with the command line that typer cannot see (combinations, files in the way): printed
    as one line, exit code 1, as every :class:`~stereorisk.errors.StereoRiskError` is."""


def require_torch_for(command: str) -> None:
    """Commands that need PyTorch say which extra brings it when it is missing."""
    from stereorisk.runtime.predict import require_torch

    require_torch(f"stereorisk {command}")  # a StereoRiskError naming the extra


def parse_recipe_value(field_name: str, raw: str, current: Any, annotation: str = "") -> Any:
    """Parse a ``--set`` value with the type of the recipe field it replaces.

    ``annotation``: the field's declared type (e.g. ``"float | None"``), which decides for fields whose
    default is None (``max_disp``, ``coarse_hypotheses``: without it "64" would stay a string).
    """
    optional = current is None or "None" in annotation
    if raw.lower() in ("none", "null") and optional:
        return None
    if isinstance(current, bool):
        if raw.lower() not in ("true", "false", "1", "0", "yes", "no"):
            raise UserError(f"--set {field_name}: expected true or false, got {raw!r}")
        return raw.lower() in ("true", "1", "yes")
    if isinstance(current, tuple):
        return parse_size(raw, f"--set {field_name}")
    kind = type(current) if current is not None else next(
        (t for t in (int, float) if annotation.split("|")[0].strip() == t.__name__), str)
    try:
        return kind(raw)
    except ValueError:
        article = "an" if kind.__name__[0] in "aeiou" else "a"
        raise UserError(f"--set {field_name}: expected {article} {kind.__name__}, got {raw!r}") from None


# A boolean option's metavar: none. Typer >= 0.2x renders a flag as "--swap <bool>" unless its
# metavar is set, which reads as if it took a value (it does not: --swap, not --swap true).
FLAG = ""


def _help_as_flag(cls: type) -> None:
    """Typer builds each command's --help option itself (with the <bool> metavar): render it as a
    flag too, wherever the installed typer defines ``get_help_option``."""
    owner = next((c for c in cls.__mro__ if "get_help_option" in vars(c)), None)
    if owner is None or getattr(owner.get_help_option, "_stereorisk", False):
        return
    original = owner.get_help_option

    def get_help_option(self, ctx):
        option = original(self, ctx)
        if option is not None:
            option.metavar = FLAG
        return option

    get_help_option._stereorisk = True  # type: ignore[attr-defined]
    owner.get_help_option = get_help_option


for _cls in (typer.core.TyperCommand, typer.core.TyperGroup):
    _help_as_flag(_cls)
MAX_GENERATED_PIXELS = 4096 * 4096  # synthetic scenes: larger ones take minutes each and GBs of memory
MAX_SYNTHETIC_COUNT = 100_000  # pairs per 'synthetic' run: 2.5x SceneFlow; names are listed up front


def parse_size(raw: str, what: str, max_pixels: int | None = None, min_side: int = 1) -> tuple[int, int]:
    """``HEIGHTxWIDTH`` -> ``(h, w)``; each side at least ``min_side``, ``h * w`` at most ``max_pixels``."""
    try:
        h, w = (int(v) for v in raw.lower().replace(",", "x").split("x"))
    except ValueError:
        raise UserError(f"{what}: expected HEIGHTxWIDTH such as 256x512, got {raw!r}") from None
    if h < min_side or w < min_side:
        raise UserError(f"{what} {raw}: each side must be at least {min_side} px")
    if max_pixels is not None and h * w > max_pixels:
        raise UserError(f"{what} {raw}: {h * w / 1e6:.0f} MP is more than the {max_pixels / 1e6:.1f} MP this "
                        "command generates; pass a smaller size such as 512x1024")
    return h, w


TRUST_HELP = ("Open a TorchScript .ts model, whose loading runs code from the file: only for a file you made "
              "(.onnx and .pt2 files are checked instead).")


def load_predictor(model: Optional[Path], options):
    """Open ``model`` (the shipped default when None) with ``options`` (a PredictorOptions) as a
    StereoModel (a StereoRiskError, printed as one line, when it cannot be opened)."""
    from stereorisk.runtime.predict import open_predictor, running_on

    predictor = open_predictor(model, options)
    if options.device == "auto":  # say what auto picked (on stdout, with the rest of the run's report)
        console.print(running_on(predictor.info))
    return predictor


def parse_formats(raw: list[str]) -> list[str]:
    from stereorisk.infer.outputs import FORMATS

    formats = [f.strip() for item in raw for f in item.split(",") if f.strip()]
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise typer.BadParameter(f"choose from {', '.join(FORMATS)} (comma-separated or repeated), got {', '.join(bad) or 'nothing'}",
                                 param_hint="--format")
    return list(dict.fromkeys(formats))


def make_out_dir(path: Path) -> Path:
    """:func:`stereorisk.io.make_out_dir` (imported on use: ``stereorisk --help`` loads no OpenCV)."""
    from stereorisk.io import make_out_dir as make

    return make(path)


def remove_created_dirs() -> None:
    """:func:`stereorisk.io.remove_created_dirs`, where a command imported it (none made a folder otherwise)."""
    io = sys.modules.get("stereorisk.io")
    if io is not None:
        io.remove_created_dirs()


def _help_text(doc: str) -> str:
    """A docstring as command help: each prose paragraph on one line (rich keeps a docstring's line
    breaks, which then wrap mid-sentence at other widths); indented example lines stay as written."""
    out = []
    for para in inspect.cleandoc(doc).split("\n\n"):
        lines = para.splitlines()
        out.append(para if any(line.startswith(" ") for line in lines) else " ".join(line.strip() for line in lines))
    return "\n\n".join(out)


def command(name: str | None = None):
    """``@app.command`` with the help text taken from the docstring by :func:`_help_text`."""

    def register(fn):
        return app.command(name, help=_help_text(fn.__doc__ or ""))(fn)

    return register


def choice(*values: str, name: str = "value"):
    """A typer callback accepting only ``values`` (None passes): a wrong choice is a usage error
    (exit 2, like any option that does not parse)."""

    def check(value):
        if value is not None and value not in values:
            raise typer.BadParameter(f"choose one of {', '.join(values)}, got {value!r}")
        return value

    return check


def iters_value(value: Optional[str]):
    """``--iters``: N fixed bisection steps or ``adaptive``; anything else is a usage error."""
    from stereorisk.runtime.predict import parse_iters

    try:
        return parse_iters(value)
    except StereoRiskError as exc:
        raise typer.BadParameter(as_flags(str(exc)).replace("--iters must be", "must be")) from None


def threads_value(value: Optional[int]) -> Optional[int]:
    """``--threads``: 1 up to this machine's CPU count (more threads than cores only slow a run
    down, and thousands exhaust the process's resources)."""
    cores = os.cpu_count() or 1
    if value is not None and not 1 <= value <= cores:
        raise typer.BadParameter(f"must be 1-{cores} (this machine has {cores} CPU cores), got {value}")
    return value


def workers_value(value: Optional[int]) -> Optional[int]:
    """``--workers``: 0 up to this machine's CPU count (each worker is a process that generates or
    decodes pairs; more than the cores only compete with training for them)."""
    cores = os.cpu_count() or 1
    if value is not None and value > cores:
        raise typer.BadParameter(f"must be 0-{cores} (this machine has {cores} CPU cores), got {value}")
    return value


def number_in(lo: float, hi: float):
    """A callback for float options: finite and within ``[lo, hi]`` (click's ranges let NaN through)."""

    def check(value: Optional[float]) -> Optional[float]:
        if value is not None and not (math.isfinite(value) and lo <= value <= hi):
            raise typer.BadParameter(f"must be a number from {lo:g} to {hi:g}, got {value}")
        return value

    return check


DEVICE_HELP = "auto (the fastest present: TensorRT, CUDA, OpenVINO, CPU; prints its pick), cpu, cuda, tensorrt, openvino."
PRECISION_HELP = "fp32, bf16 (layers in bf16; sampling, softmax, risk head in fp32: OpenVINO or a .pt checkpoint) or int8 (an INT8 export, stereorisk export --int8; without --model the shipped one's)."
MODEL_HELP = "Model: .onnx/.ts/.pt2/.pt, ARCH:PATH for ACVNet/GwcNet weights, sgbm for OpenCV StereoSGBM, or a shipped model's name, as stereorisk models lists them (default: the shipped model)."
HEAD_HELP = "Test-time head of a checkpoint: risk (L1-risk minimiser), huber (Huber-risk minimiser, --beta) or expectation (soft-argmin); same weights (default: the checkpoint's; ACVNet/GwcNet: expectation)."
SOLVER_HELP = "L1-risk solver of a checkpoint: bisect (the paper's) or exact (closed form; Laplacian kernel)."
KERNEL_HELP = "L1-risk interpolation kernel of a checkpoint: laplacian (the paper's) or gaussian."
SIGMA_HELP = "L1-risk kernel bandwidth of a checkpoint, px (the paper's: 1.1)."
TOL_HELP = "Stopping tolerance on |G| of the adaptive bisection (--iters adaptive; the paper's: 0.1)."
BETA_HELP = "Huber threshold of --head huber, px (the paper's loss ablation: 1, 4, 10)."
ITERS_HELP = ("Risk-head bisection steps of a .pt checkpoint: N, or 'adaptive' for the paper's tolerance-stopped "
              "Algorithm 1 (default: 11, the same fixed steps as an export, so a .pt and its ONNX agree).")
THREADS_HELP = "Intra-op CPU threads, at most the CPU count (default: the runtime's)."

# The options every command that runs a model shares (infer, eval, submit), declared once: the
# command says so with @model_options and receives them as one PredictorOptions (``options``).
ModelOption = Annotated[Optional[Path], typer.Option("--model", "-m", help=MODEL_HELP)]
SHARED_OPTIONS = (  # (parameter, annotation, default), in --help order
    ("trust_model", Annotated[bool, typer.Option("--trust-model", metavar=FLAG, help=TRUST_HELP)], False),
    ("device", Annotated[str, typer.Option("--device", callback=choice(*DEVICES), help=DEVICE_HELP)], "auto"),
    ("precision", Annotated[str, typer.Option("--precision", callback=choice("fp32", "bf16", "int8"), help=PRECISION_HELP)], "fp32"),
    ("threads", Annotated[Optional[int], typer.Option("--threads", callback=threads_value, help=THREADS_HELP)], None),
    ("iters", Annotated[Optional[str], typer.Option("--iters", callback=iters_value, help=ITERS_HELP)], None),
    ("head", Annotated[Optional[str], typer.Option("--head", callback=choice(*HEADS), help=HEAD_HELP)], None),
    ("solver", Annotated[Optional[str], typer.Option("--solver", callback=choice("bisect", "exact"), help=SOLVER_HELP)], None),
    ("kernel", Annotated[Optional[str], typer.Option("--kernel", callback=choice(*KERNELS), help=KERNEL_HELP)], None),
    ("sigma", Annotated[Optional[float], typer.Option("--sigma", callback=number_in(0.01, 100.0), help=SIGMA_HELP)], None),
    ("tol", Annotated[Optional[float], typer.Option("--tol", callback=number_in(1e-6, 1.0), help=TOL_HELP)], None),
    ("beta", Annotated[Optional[float], typer.Option("--beta", callback=number_in(0.01, 1024.0), help=BETA_HELP)], None),
)
# export sets the head it builds in with the same three
KernelOption, SigmaOption, BetaOption = (a for n, a, _ in SHARED_OPTIONS if n in ("kernel", "sigma", "beta"))


def gather(table, build, into: str):
    """A decorator: the parameters of ``table`` (``(name, annotation, default)``, in --help order)
    become flags of the command, after its own, and reach it as one typed value ``into`` =
    ``build(**their values)`` (a request or options object instead of dozens of keywords)."""
    import functools

    def decorate(fn):
        own = [p for name, p in inspect.signature(fn).parameters.items() if name != into]
        added = [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=ann, default=default)
                 for name, ann, default in table]
        names = [p.name for p in added]

        @functools.wraps(fn)
        def run(**kwargs):
            value = build(**{n: kwargs.pop(n) for n in names})
            return fn(**kwargs, **{into: value})

        run.__signature__ = inspect.Signature([p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own] + added)
        run.__annotations__ = {**{k: v for k, v in fn.__annotations__.items() if k != into},
                               **{p.name: p.annotation for p in added}}
        return run

    return decorate


def _predictor_options(**values):
    from stereorisk.runtime.options import PredictorOptions

    return PredictorOptions(**values)


# A command that runs a model: its ``options`` parameter becomes the shared options above, handed
# to it as one :class:`~stereorisk.runtime.options.PredictorOptions`.
model_options = gather(SHARED_OPTIONS, _predictor_options, "options")


class ConsoleReporter:
    """A run's interim lines on the terminal (:class:`~stereorisk.reporting.Reporter`): ``info`` on
    stdout with the report, warnings on stderr, and a progress bar on stderr once a run has two
    pairs or more (or a total still unknown); use it as a context manager (the bar ends with it)."""

    def __init__(self, label: str) -> None:
        self.label, self._bar, self._task = label, None, None

    def info(self, line: str) -> None:
        console.print(line)

    def warn(self, line: str) -> None:
        err_console.print(f"warning: {line}")

    def progress(self, done: int, total: Optional[int]) -> None:
        if self._bar is None:
            if total is not None and total < 2:
                return
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            columns = (TextColumn(self.label), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
            self._bar = Progress(*columns, console=err_console, transient=True)
            self._bar.start()
            self._task = self._bar.add_task(self.label, total=total)
        self._bar.update(self._task, completed=done, total=total)

    def __enter__(self) -> "ConsoleReporter":
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.stop()


def renamed(old: str, new: str, what: str):
    """The callback of a hidden option under its old name: refused in one line naming the new one
    (one option name, one meaning across commands)."""

    def refuse(value):
        if value is not None:
            raise typer.BadParameter(f"{old} is now {new} ({what}); pass {new} {value}", param_hint=old)
        return value

    return refuse
