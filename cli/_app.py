"""The ``needlefuse`` command line.

Command functions stay thin: they parse options, call library code, render
results on stdout and turn domain errors into one line on stderr and an exit
code (see :data:`EXIT_CODES`).
"""

from __future__ import annotations

from . import _startup

if _startup.is_console_script():
    _startup.install()  # first: Ctrl-C while typer and rich load is one line, exit 130

import errno  # noqa: E402 - after the start-up SIGINT handler
import gc  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402
import traceback  # noqa: E402
from collections.abc import Callable, Iterator, Sequence  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import typer  # noqa: E402
from rich.console import Console  # noqa: E402
from typer.core import TyperCommand, TyperGroup  # noqa: E402

from ._startup import EXIT_INTERRUPTED, Interrupted  # noqa: E402
from ._text import printable  # noqa: E402

# Start-up stays light (``needlefuse --help`` well under 0.5 s): numpy, scipy,
# numba, h5py, matplotlib and the model/data/fusion layers are imported inside
# the commands that need them, never at module level.

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_DATA = 3
EXIT_WRITE = 4
EXIT_CODES = {
    EXIT_OK: "success",
    EXIT_INTERNAL: "internal error (a bug: please report it; --debug shows the traceback)",
    EXIT_USAGE: "usage error (bad option or argument, output exists without --force)",
    EXIT_DATA: "bad input data (a log that is missing, unreadable or not valid format 1.x)",
    EXIT_WRITE: "cannot write output (disk full, read-only, no permission, a file where a folder "
    "should be, stdout closed or full; nothing is left half-written)",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C: one line, temporary files removed; it names any output "
    "already written in full)",
}

_EXIT_HELP = "Exit codes: " + "; ".join(f"{k} {v.split(' (')[0]}" for k, v in EXIT_CODES.items()) + "."

#: Where the metrics, the JSON reports and their fields are defined.
_EVALUATION_DOC = "'needlefuse docs evaluation'"  # the docs ship with the package

#: File suffixes that name a file, refused where a folder is expected.
_FILE_SUFFIXES = (".h5", ".hdf5", ".png", ".pdf", ".svg", ".json")


def _hide_flag_types(params: list[Any]) -> list[Any]:
    # a flag takes no value: no "<bool>" next to it in the help
    for p in params:
        if getattr(p, "is_flag", False):
            p.metavar = ""
    return params


def _usage_error(err: Any) -> str:
    """A click usage error as one line (keeps click's "Did you mean" hints)."""
    message = " ".join(err.format_message().split())
    ctx = getattr(err, "ctx", None)
    where = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
    return printable(f"error: {message}{where}")


class _Command(TyperCommand):
    """A command whose flags show no type in the help, and whose variant names are checked first."""

    def get_params(self, ctx: Any) -> list[Any]:
        return _hide_flag_types(super().get_params(ctx))

    def check_variant_names(self, ctx: Any, args: list[str]) -> None:
        """Refuse an unknown name in --models/--model from the raw arguments (exit 2).

        Before typer converts any option: its conversion imports pydantic (~0.2 s), and a
        usage error should be instant.  A malformed command line is left to the full parse.
        """
        from typer._click.exceptions import ClickException

        try:
            sub = ctx.__class__(self, info_name=self.name, parent=ctx, resilient_parsing=True)
            opts, _, _ = self.make_parser(sub).parse_args(args=list(args))
        except ClickException:
            return
        raw = opts.get("models", opts.get("model"))
        if raw is not None:
            _resolve_models([raw] if isinstance(raw, str) else list(raw), [])


class _Group(TyperGroup):
    """The ``needlefuse`` group: usage errors are one ``error: ...`` line on stderr, exit 2.

    Click (bundled with typer) would print a boxed panel; here the app runs
    with ``standalone_mode=False`` and formats the exceptions itself, for
    :func:`main` and for ``CliRunner`` alike.
    """

    def get_params(self, ctx: Any) -> list[Any]:
        return _hide_flag_types(super().get_params(ctx))

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        # the group's own options are converted by typer (pydantic) before the command is
        # found: the command's variant names are checked first, from the raw arguments
        if not ctx.resilient_parsing:
            from typer._click.exceptions import ClickException

            try:
                _, rest, _ = self.make_parser(ctx).parse_args(args=list(args))
            except ClickException:
                rest = []
            cmd = self.get_command(ctx, rest[0]) if rest else None
            if isinstance(cmd, _Command):
                cmd.check_variant_names(ctx, rest[1:])
        return super().parse_args(ctx, args)

    def main(self, args: Sequence[str] | None = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True,
             windows_expand_args: bool = True, **kwargs: Any) -> Any:
        a = (prog_name, complete_var)
        kwargs["windows_expand_args"] = windows_expand_args
        if not standalone_mode:
            return super().main(args, *a, standalone_mode=False, **kwargs)
        from typer._click.exceptions import ClickException, NoArgsIsHelpError  # typer bundles click
        from typer.exceptions import Abort

        previous_hook = sys.unraisablehook
        sys.unraisablehook = _quiet_unraisable
        try:
            rv = super().main(args, *a, standalone_mode=False, **kwargs)
        except (Interrupted, KeyboardInterrupt):
            _interrupted()
        except NoArgsIsHelpError as err:
            # the help is already printed (rich) or in the message (plain)
            if err.format_message().strip():
                sys.stdout.write(err.format_message().rstrip() + "\n")
            sys.exit(EXIT_OK)
        except ClickException as err:
            sys.stderr.write(_usage_error(err) + "\n")
            sys.exit(err.exit_code if err.exit_code != 1 else EXIT_USAGE)
        except Abort:
            _interrupted()
        finally:
            gc.collect()  # h5py objects of a failed write go now, while their noise is dropped
            sys.unraisablehook = previous_hook
        sys.exit(rv if isinstance(rv, int) else EXIT_OK)

    def invoke(self, ctx: Any) -> Any:
        # typer turns a KeyboardInterrupt inside a command into a silent exit 130: say so
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt:
            raise Interrupted() from None


def _interrupted() -> None:
    """Ctrl-C: one line, exit 130 (temporary files are already removed by the unwinding).

    An output renamed into place before Ctrl-C came is complete and stays: the
    line names it (a script that sees 130 would otherwise distrust a whole file).
    """
    line = "interrupted"
    atomic = sys.modules.get("needlefuse.data._atomic")  # nothing written if never imported
    count, recent = atomic.committed() if atomic is not None else (0, [])
    if count:
        names = list(dict.fromkeys(printable(str(p)) for p in recent))
        more = count - len(recent)
        line += f" after writing {', '.join(names)} in full" + (f" (and {more} more)" if more else "")
    try:
        sys.stderr.write(line + "\n")
        sys.stderr.flush()
    except (OSError, ValueError):
        pass
    sys.exit(EXIT_INTERRUPTED)


def _quiet_unraisable(info: Any) -> None:
    """Drop h5py's "Exception ignored in ... __dealloc__" tracebacks (left by a failed write).

    The failure itself is reported as one ``error:`` line; ``--debug`` keeps them.
    """
    if _state["debug"] or "h5py" not in str(getattr(info, "object", "")):
        sys.__unraisablehook__(info)


app = typer.Typer(
    name="needlefuse",
    cls=_Group,
    help=(
        "Estimate needle deflection during insertion from base force/torque, "
        "with ultrasound fused in.\n\n" + _EXIT_HELP
    ),
    pretty_exceptions_enable=False,
    no_args_is_help=True,
    add_completion=True,
    context_settings={"help_option_names": ["-h", "--help"]},
)

_state = {"debug": False}


def _stderr() -> Console:
    return Console(stderr=True, highlight=False, soft_wrap=True, emoji=False)


class _ResultsConsole(Console):
    """stdout: a closed pipe is an error to report (exit 4), not rich's silent exit 1."""

    def on_broken_pipe(self) -> None:
        raise BrokenPipeError(errno.EPIPE, os.strerror(errno.EPIPE))


def _stdout() -> Console:
    # a pipe or file gets 120 columns rather than rich's 80, so tables do not wrap
    width = None if sys.stdout.isatty() else 120
    return _ResultsConsole(highlight=False, soft_wrap=False, width=width, emoji=False)


def _err_line(text: str) -> None:
    """One line on stderr, control characters escaped (names from files cannot forge lines)."""
    _stderr().print(printable(text), markup=False)


def _fail(message: str, code: int) -> typer.Exit:
    # one line, no markup interpretation of file names, control characters escaped
    _err_line(f"error: {message}")
    return typer.Exit(code)


def _silence_stdout() -> None:
    # stdout is closed or full: later flushes (at exit too) go to /dev/null, quietly
    try:
        fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, sys.stdout.fileno())
        os.close(fd)
    except (OSError, ValueError, AttributeError):  # no real file descriptor (tests)
        pass


def _stdout_failed(err: OSError) -> typer.Exit:
    _silence_stdout()
    reason = os.strerror(err.errno) if err.errno else str(err)
    return _fail(f"<stdout>: cannot write output ({reason})", EXIT_WRITE)


def _write_out(text: str) -> None:
    """Write ``text`` to stdout and flush; a closed or full stdout is one line and exit 4."""
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except OSError as err:
        raise _stdout_failed(err) from None


def _print_out(*items: Any, plain: bool = True) -> None:
    """Print result lines (``plain``: escaped text, no markup) or rich renderables on stdout.

    A closed or full stdout (``| head -c 10``, ``> /dev/full``) is one line and exit 4.
    """
    try:
        out = _stdout()
        for item in items:
            out.print(printable(item) if plain else item, markup=False if plain else None)
        sys.stdout.flush()
    except OSError as err:
        raise _stdout_failed(err) from None


@contextmanager
def _domain_errors() -> Iterator[None]:
    """Library errors become one stderr line: a bad parameter exits 2, anything else exits 3.

    :class:`~needlefuse.model.ParameterError` (a bad option value) is a usage
    error; :class:`~needlefuse.model.DataError` (``LogFormatError`` included)
    and every other :class:`~needlefuse.model.NeedlefuseError` is bad input data.
    With ``--debug`` the traceback comes first; the exit code stays the same.
    """
    try:
        yield
    except typer.Exit:  # an error already reported (one line)
        raise
    except Exception as err:
        # imported here, on the error path: a command that fails early (a usage error)
        # never pays for loading the layers
        from needlefuse.data._atomic import OutputError
        from needlefuse.model import NeedlefuseError, ParameterError

        if isinstance(err, OutputError):  # any failed write: disk full, read-only, no permission, ...
            if _state["debug"]:
                traceback.print_exc(file=sys.stderr)
            raise _fail(str(err), EXIT_WRITE) from None
        if not isinstance(err, NeedlefuseError):
            raise
        if _state["debug"]:
            traceback.print_exc(file=sys.stderr)
        code = EXIT_USAGE if isinstance(err, ParameterError) else EXIT_DATA
        raise _fail(str(err).strip() or type(err).__name__, code) from None


@contextmanager
def _writing(target: object) -> Iterator[None]:
    """A failure to create ``target`` (a folder, the cache's lock) is one line and exit 4."""
    try:
        yield
    except OSError as err:
        if _state["debug"]:
            traceback.print_exc(file=sys.stderr)
        if hasattr(err, "reason") and hasattr(err, "path"):  # an OutputError: names its file
            raise _fail(str(err), EXIT_WRITE) from None
        reason = os.strerror(err.errno) if err.errno else str(err)
        raise _fail(f"{target}: cannot write output ({reason})", EXIT_WRITE) from None


def _warn(message: str) -> None:
    _err_line(f"warning: {message}")


def _require_folder(path: Path) -> None:
    """Refuse a file (or a file-like name such as ``fig.png``) where a folder is expected."""
    if path.exists() and not path.is_dir():
        raise _fail(f"{path}: is a file, not a folder", EXIT_USAGE)
    if not path.exists() and path.suffix.lower() in _FILE_SUFFIXES:
        raise _fail(
            f"{path}: looks like a file name ({path.suffix}); this option takes a folder", EXIT_USAGE
        )


@contextmanager
def _progress(description: str, total: int | None = None) -> Iterator[Callable[[int, int], None] | None]:
    """A rich progress bar on stderr, only when stderr is a terminal.

    ``total`` is known from the start; the bar is transient, and callers print
    their result lines only after the ``with`` block, so the two never mix.
    """
    if not sys.stderr.isatty():
        yield None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=_stderr(),
        transient=True,
    ) as bar:
        task = bar.add_task(description, total=total)

        def update(done: int, total_now: int) -> None:
            bar.update(task, completed=done, total=total if total is not None else total_now)

        yield update


def _split_csv(values: list[str] | None) -> list[str]:
    out: list[str] = []
    for v in values or []:
        out.extend(x.strip() for x in v.split(",") if x.strip())
    return out


def _print_version(value: bool) -> None:
    if value:
        from needlefuse import __version__

        typer.echo(f"needlefuse {__version__}")
        raise typer.Exit(EXIT_OK)


@app.callback()
def _main(
    debug: bool = typer.Option(
        False, "--debug", help="Show the traceback of an error (the exit code stays the same)."
    ),
    show_version: bool = typer.Option(
        False, "--version", callback=_print_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    _state["debug"] = debug


@app.command(cls=_Command)
def simulate(
    out_dir: Path = typer.Argument(
        ..., metavar="OUT_DIR", help="Folder for the logs (created if missing)."
    ),
    tissue: list[str] | None = typer.Option(
        None, "--tissue", "-t", help="Tissue preset (repeatable). Default: the benchmark's three."
    ),
    trials: int = typer.Option(6, "--trials", min=1, help="Trials per tissue."),
    seed: int = typer.Option(0, "--seed", help="Random seed (same seed, same logs)."),
    us_rate_hz: float = typer.Option(
        20.0, "--us-rate", min=0.0, help="Ultrasound detection rate, Hz (0: none)."
    ),
    final_depth_mm: float = typer.Option(
        140.0, "--final-depth-mm", min=1.0, help="Final insertion depth, mm (less than the needle's 190 mm)."
    ),
    force: bool = typer.Option(False, "--force", help="Overwrite existing logs."),
    three_d: bool = typer.Option(
        False, "--3d",
        help="3D with needle roll (format 1.1 logs); implied by --flip-at and --roll-offset-deg.",
    ),
    flip_at_mm: list[float] | None = typer.Option(
        None, "--flip-at", metavar="MM",
        help="Turn the needle by 180 degrees at this depth, mm (repeatable; implies --3d).",
    ),
    roll_offset_deg: float | None = typer.Option(
        None, "--roll-offset-deg",
        help="Roll before the first flip, degrees (implies --3d; default 4: the bevel's misalignment).",
    ),
    flip_duration_s: float = typer.Option(
        0.3, "--flip-duration-s",
        help="How long a flip takes, s (the needle keeps advancing).",
    ),
    template_gap_mm: float | None = typer.Option(
        None, "--template-gap", metavar="MM",
        help="The needle passes through a grid template this far in front of the tissue, mm "
        "(format 1.1 logs; e.g. 20).",
    ),
    template_sensed: bool | None = typer.Option(
        None, "--template-sensed/--no-template-sensed",
        help="With --template-gap: log the template's force on the needle (default: sensed).",
    ),
) -> None:
    """Simulate insertion experiments: one log per tissue, OUT_DIR/<tissue>.h5.

    With --3d, --flip-at or --roll-offset-deg the needle rolls about its axis
    and both lateral planes are simulated; with --template-gap the needle
    passes through a grid template (format 1.1 logs, 'needlefuse docs simulator')."""
    import math

    from needlefuse.data import (
        CONTRAST_TISSUES,
        TISSUES,
        GridTemplate,
        InsertionProtocol,
        RollSchedule,
        SensorModel,
        paper_needle,
        simulate_log,
        write_log,
    )
    from needlefuse.model import ParameterError

    free_mm = paper_needle().length_m * 1e3
    if final_depth_mm >= free_mm:
        raise _fail(
            f"--final-depth-mm: {final_depth_mm:g} mm is not less than the needle's free length "
            f"{free_mm:g} mm",
            EXIT_USAGE,
        )
    # the default is the benchmark family; the contrast family only on request
    known = {**TISSUES, **CONTRAST_TISSUES}
    names = _split_csv(tissue) or list(TISSUES)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise _fail(f"unknown tissue {unknown[0]!r}; known: {', '.join(known)}", EXIT_USAGE)
    roll = None
    if three_d or flip_at_mm or roll_offset_deg is not None:
        flips_mm = sorted(flip_at_mm or ())
        twice = [a for a, b in zip(flips_mm, flips_mm[1:]) if a == b]
        if twice:
            raise _fail(f"--flip-at: {twice[0]:g} mm given twice", EXIT_USAGE)
        try:
            offset = {} if roll_offset_deg is None else {"offset_rad": math.radians(roll_offset_deg)}
            roll = RollSchedule(flips_m=tuple(f / 1e3 for f in flips_mm),
                                flip_duration_s=flip_duration_s, **offset)
            speed = InsertionProtocol().speed_m_per_s
            for n in names:  # every flip while the logged insertion advances
                roll.check_protocol(known[n].pre_insertion_m, final_depth_mm / 1e3, speed)
        except ParameterError as err:
            msg = str(err)
            for key, opt in (("flips_m", "--flip-at"), ("offset_rad", "--roll-offset-deg"),
                             ("flip_duration_s", "--flip-duration-s")):
                if msg.startswith(key):
                    msg = opt + msg[len(key):]
            raise _fail(msg, EXIT_USAGE) from None
    template = None
    if template_gap_mm is None:
        if template_sensed is not None:
            raise _fail("--template-sensed/--no-template-sensed: needs --template-gap", EXIT_USAGE)
    else:
        if not (math.isfinite(template_gap_mm) and template_gap_mm >= 0):
            raise _fail(f"--template-gap: must be a finite distance >= 0 mm, got {template_gap_mm:g}",
                        EXIT_USAGE)
        template = GridTemplate(gap_m=template_gap_mm / 1e3,
                                sensed=True if template_sensed is None else template_sensed)
    _require_folder(out_dir)
    targets = [out_dir / f"{n}.h5" for n in names]
    existing = [p for p in targets if p.exists()]
    if existing and not force:
        raise _fail(f"{existing[0]}: exists (use --force to overwrite)", EXIT_USAGE)
    for target in existing:
        _check_output(target, force)  # --force replaces regular files only
    with _writing(out_dir):
        out_dir.mkdir(parents=True, exist_ok=True)
    from .evaluation._space import ensure_room_for_log

    sensors = SensorModel(us_rate_hz=us_rate_hz) if us_rate_hz > 0 else SensorModel(include_us=False)
    protocol = InsertionProtocol(final_depth_m=final_depth_mm / 1e3)
    with _domain_errors(), _progress("simulating", len(names) * trials) as progress:
        for k, (name, path) in enumerate(zip(names, targets)):
            step = None if progress is None else (lambda done, _n, k=k: progress(k * trials + done, _n))
            log = simulate_log(
                name, n_trials=trials, seed=seed, sensors=sensors, protocol=protocol, roll=roll,
                template=template, progress=step,
            )
            ensure_room_for_log(log, path)  # HDF5 can crash on a full disk: check first
            write_log(log, path)
    # after the bar: result lines never mix with it
    _print_out(*(f"{path}  {name}  {trials} trials" for name, path in zip(names, targets)))


def _format_1_1_note(log: Any) -> str:
    """What a log holds beyond format 1.0 (roll, x data, template), "" for none."""
    trials = list(log.trials.values())

    def count(pred: Callable[[Any], bool]) -> int:
        return sum(1 for t in trials if pred(t))

    parts = []
    for what, n in (
        ("roll", count(lambda t: t.ft.roll_rad is not None)),
        ("x data", count(lambda t: t.has_x_data)),
        ("template", count(lambda t: t.template_gap_m is not None)),
    ):
        if n:
            parts.append(f"{what} in {n} trial{'s' if n != 1 else ''}")
    sensed = count(lambda t: t.ft.template_force is not None)
    if sensed:
        parts.append(f"template force sensed in {sensed}")
    return ("; " + ", ".join(parts)) if parts else ""


@app.command(cls=_Command)
def check(
    logs: list[Path] = typer.Argument(..., metavar="LOG", help="Log files to validate."),
) -> None:
    """Validate logs against format 1.x: exit 0 if all are valid, else 3 (one line per bad file).

    A valid log that cannot be evaluated (e.g. a trial whose force/torque
    rows are all dropped) or holds physically implausible samples (docs/log-format.md:
    saturation, moments above what the needle carries before yielding) gets a warning
    line on stderr; the exit code stays 0.  A log must be self-contained (no external
    links, virtual datasets or external storage), and its detections must pass the
    online estimator's rules (z on the needle, times within the force/torque span)."""
    bad = 0
    for path in logs:
        if not os.path.lexists(path):
            # said before the data layer (numpy, h5py) loads: a mistyped name answers at once
            bad += 1
            _err_line(f"invalid: {path}: no such file")
            continue
        from needlefuse.data import LogFormatError, plausibility_warnings, read_log
        from needlefuse.data._plausibility import unit_warnings

        try:
            log = read_log(path)
            warnings = plausibility_warnings(log) + unit_warnings(log)
        except LogFormatError as e:
            bad += 1
            _err_line(f"invalid: {e}")
            continue
        except MemoryError:
            bad += 1
            _err_line(f"invalid: {path}: input too large (out of memory)")
            continue
        tissues = sorted({t.tissue for t in log.trials.values()})
        n_ft = sum(len(t.ft) for t in log.trials.values())
        _print_out(
            f"ok: {path}: format {log.format_version}, {len(log.trials)} trials, "
            f"{n_ft} force/torque samples, tissues: {', '.join(tissues)}"
            + _format_1_1_note(log)
        )
        for t in log.trials.values():
            if not t.ft.valid.any():
                _warn(f"{path}: /trials/{t.name}: no usable force/torque sample (every wrench row is NaN)")
        for w in warnings:  # thresholds: docs/log-format.md
            _warn(w)
    if bad:
        raise typer.Exit(EXIT_DATA)


def _finite_json(doc: Any, path: str = "") -> tuple[Any, list[str]]:
    """``doc`` with every non-finite float replaced by None, and where they were.

    JSON has no NaN or Infinity (``json.dumps`` would write them, and strict
    parsers reject the file); an extreme log can make a metric overflow.
    """
    if isinstance(doc, float) and not math.isfinite(doc):
        return None, [path or "/"]
    if isinstance(doc, dict):
        out: dict[str, Any] = {}
        where: list[str] = []
        for k, v in doc.items():
            out[k], w = _finite_json(v, f"{path}/{k}")
            where += w
        return out, where
    if isinstance(doc, list):
        items = [_finite_json(v, f"{path}/{i}") for i, v in enumerate(doc)]
        return [v for v, _ in items], [p for _, w in items for p in w]
    return doc, []


def _emit(report: Any, as_json: bool, tables: list[Any], *, timing: bool = True) -> None:
    """Warnings on stderr; the JSON report or the rich tables on stdout."""
    doc: Any = None
    where: list[str] = []
    if as_json:
        doc, where = _finite_json(report.to_json() if timing else report.to_json(timing=False))
        if where:
            note = (f"{len(where)} non-finite value(s) in the report written as null "
                    f"(first at {where[0]})")
            doc["warnings"] = [*doc.get("warnings", []), note]
            report.warnings.append(note)
    for w in report.warnings:
        _warn(w)
    if as_json:
        # one write: all of it or an error; allow_nan=False: never invalid JSON
        _write_out(json.dumps(doc, indent=2, allow_nan=False) + "\n")
        return
    _print_out(*tables, plain=False)


def _resolve_models(models: list[str] | None, default: list[str]) -> list[str]:
    # the light list of names: a typo is rejected before numpy, scipy or numba load
    from .evaluation._names import VARIANT_NAMES

    names = _split_csv(models) or default
    for n in names:
        if n not in VARIANT_NAMES:
            raise _fail(f"unknown model {n!r}; known: {', '.join(VARIANT_NAMES)}", EXIT_USAGE)
    return list(dict.fromkeys(names))


def _load_logs(paths: list[Path]) -> list[Any]:
    from needlefuse.data import read_log

    with _domain_errors():
        return [read_log(p) for p in paths]


def _default_logs() -> list[Path]:
    from .evaluation import BENCHMARK_TRIALS, benchmark_dir, benchmark_logs

    def notify(problem: str | None) -> None:
        # called (under the cache's lock) only when the benchmark is simulated
        if problem is None:
            _err_line(f"simulating the built-in benchmark once (cached in {benchmark_dir()}) ...")
        else:
            _warn(f"{benchmark_dir()}: {problem}: rebuilding the cached benchmark ...")

    with (
        _writing(benchmark_dir()),
        _domain_errors(),
        _progress("simulating benchmark", BENCHMARK_TRIALS) as progress,
    ):
        return benchmark_logs(progress=progress, notify=notify)


_JSON_HELP = f"Print the JSON report only (layout in {_EVALUATION_DOC})."


def _read_configs(paths: list[Path] | None, allowed: Sequence[str]) -> dict[str, Any]:
    """``--config`` files by the variant they are for (kf-us's also serves kf-us-smoothed).

    A bad file is a usage error (exit 2) naming the file and the key."""
    if not paths:  # nothing to read: the filter layer stays unloaded
        return {}
    from needlefuse.fusion import read_config

    configs: dict[str, Any] = {}
    with _domain_errors():
        for path in paths or []:
            cfg, variant, _ = read_config(path)
            if variant in configs:
                raise _fail(f"{path}: a second --config for {variant!r}", EXIT_USAGE)
            configs[variant] = cfg
    bases = {"kf-us" if m.startswith("kf-us") else m for m in allowed}
    for variant in configs:
        if variant not in bases:
            raise _fail(
                f"--config: the file is for {variant!r}, which is not among the variants run "
                f"({', '.join(allowed)})", EXIT_USAGE,
            )
    return configs


def _run_with(variant: Any, needle: Any, trial: Any, configs: dict[str, Any]) -> Any:
    """The variant's estimate, with its ``--config`` if one was given."""
    cfg = configs.get(variant.tuned_as) if variant.tuned_as else None
    return variant.run(needle, trial, cfg)


_CONFIG_HELP = "Filter configuration from 'needlefuse tune' (TOML; repeatable, one per kf variant)."


def _cross_validated(
    paths: list[Path], names: list[str], depths_mm: Sequence[float] | None, configs: dict[str, Any],
    jobs: int, scheduler: str | None, max_evaluations: int,
) -> Any:
    """``evaluate --cv``: tune per held-out trial, then evaluate each trial with its own configuration."""
    from .evaluation import evaluate_logs, get_variant
    from .evaluation._tune import cross_validate

    if configs:
        raise _fail("--cv tunes its own configurations: it cannot be combined with --config", EXIT_USAGE)
    tuned = sorted({v.tuned_as for v in map(get_variant, names) if v.tuned_as})
    if not tuned:
        raise _fail("--cv: none of the variants is a filter (kf, kf-us, kf-us-smoothed): nothing to tune",
                    EXIT_USAGE)
    loaded = _load_logs(paths)
    file_names = [str(lg.path) for lg in loaded]
    with _domain_errors(), _progress("cross-validating (tuning per held-out trial)") as progress:
        cvr = cross_validate(loaded, tuned, names=file_names, jobs=jobs if jobs > 1 else None,
                             scheduler=scheduler, progress=progress, max_evaluations=max_evaluations)
    with _domain_errors():
        report = evaluate_logs(loaded, names, depths_mm=depths_mm, trial_configs=cvr.trial_configs)
    report.warnings.extend(cvr.skipped)
    report.provenance["cross_validation"] = {
        "scheme": "leave-one-trial-out per tissue", "tuned": tuned, "folds": cvr.folds,
    }
    # the figures of the tuned variants are held-out ones: say so in the table and the JSON
    held = [n for n in names if get_variant(n).tuned_as in tuned]
    report.held_out = {"scheme": "leave-one-trial-out per tissue", "variants": held}
    for row in report.results:
        if row["model"] in held:  # false for a tissue with nothing to tune on (one trial: defaults)
            row["held_out"] = row.get("sigma") == "tuned"
    return report


@app.command(cls=_Command)
def evaluate(
    logs: list[Path] | None = typer.Argument(
        None, metavar="LOG", help="Logs to evaluate. Default: the built-in synthetic benchmark (18 trials)."
    ),
    models: list[str] | None = typer.Option(
        None, "--models", "-m", metavar="LIST",
        help="Comma-separated variants (default: model1,model2,model3).",
    ),
    as_json: bool = typer.Option(False, "--json", help=_JSON_HELP),
    depths: str | None = typer.Option(
        None, "--depths", metavar="LIST",
        help="Comma-separated t-test depths in mm (default: 1/4, 1/2, 3/4 and all of each tissue's "
        "common final depth, the paper's fractions).",
    ),
    jobs: int = typer.Option(
        1, "--jobs", "-j", min=1, metavar="N", help="Files in parallel (worker processes)."
    ),
    no_timing: bool = typer.Option(
        False, "--no-timing", help="Leave the timing block out of the JSON report (byte-stable output)."
    ),
    config: list[Path] | None = typer.Option(None, "--config", metavar="TUNED.toml", help=_CONFIG_HELP),
    cv: bool = typer.Option(
        False, "--cv",
        help="Leave-one-trial-out per tissue: tune the kf variants on the other trials, evaluate on "
        "the held-out one ('needlefuse docs tuning').",
    ),
    scheduler: str | None = typer.Option(
        None, "--scheduler", metavar="ADDRESS", help="With --cv: tune on a Dask cluster (needlefuse\\[dask])."
    ),
    cv_evaluations: int = typer.Option(
        200, "--cv-evaluations", min=1, metavar="N",
        help="With --cv: objective evaluations per fold's tuning.",
    ),
) -> None:
    """Tip-path errors per estimator variant and tissue (the paper's Tables II-III).

    Variants: model1, model2, model3 (the paper's closed forms), kf (Kalman
    filter, force/torque only), kf-us (with ultrasound, online replay),
    kf-us-smoothed (offline RTS smoother).  The metrics and the JSON report
    are defined in 'needlefuse docs evaluation'."""
    # the options first, before the layers load: a usage error is instant
    names = _resolve_models(models, ["model1", "model2", "model3"])
    depths_mm: tuple[float, ...] | None = None  # the paper's fractions of each tissue's final depth
    if depths:
        try:
            depths_mm = tuple(float(x) for x in depths.split(",") if x.strip())
        except ValueError:
            raise _fail(f"--depths: not a comma-separated list of numbers: {depths!r}", EXIT_USAGE) from None
    if scheduler and not cv:
        raise _fail("--scheduler: only used with --cv (the tuning runs there)", EXIT_USAGE)
    configs = _read_configs(config, names)
    from ._render import evaluation_tables
    from .evaluation import evaluate_logs

    paths = list(logs) if logs else _default_logs()
    if cv:
        report = _cross_validated(paths, names, depths_mm, configs, jobs, scheduler, cv_evaluations)
    else:
        with _domain_errors(), _progress("evaluating", len(paths)) as progress:
            # paths, not loaded logs: each file is read where it is evaluated (a
            # worker process with --jobs)
            report = evaluate_logs(paths, names, depths_mm=depths_mm, progress=progress, jobs=jobs,
                                   configs=configs)
        if configs:
            report.provenance["configs"] = {v: str(p) for v, p in zip(configs, config or [])}
    if not logs:
        from .evaluation import benchmark_provenance

        report.provenance["benchmark"] = benchmark_provenance()
    if not report.results:
        for w in report.warnings:
            _warn(w)
        raise _fail("no trial could be evaluated (see the warnings above): nothing to evaluate", EXIT_DATA)
    _emit(report, as_json, evaluation_tables(report), timing=not no_timing)


@app.command(cls=_Command)
def identify(
    logs: list[Path] | None = typer.Argument(
        None, metavar="LOG", help="Logs with reference shapes. Default: the built-in synthetic benchmark."
    ),
    max_order: int = typer.Option(
        2, "--max-order", min=0, max=8, metavar="M", help="Highest load polynomial order."
    ),
    as_json: bool = typer.Option(False, "--json", help=_JSON_HELP),
) -> None:
    """Load-shape identification on the final shape (the paper's Table I).

    The fit and its JSON report are defined in 'needlefuse docs evaluation'."""
    from ._render import identification_table
    from .evaluation import identify_logs

    paths = list(logs) if logs else _default_logs()
    loaded = _load_logs(paths)
    with _domain_errors():
        report = identify_logs(loaded, max_order=max_order)
    if not report.results:
        raise _fail("no trial has a reference shape snapshot: nothing to identify", EXIT_DATA)
    _emit(report, as_json, [identification_table(report)])


def _check_output(path: Path, force: bool, example: str = "results.h5") -> None:
    if path.is_dir():
        raise _fail(f"{path}: is a directory; --out takes a file name (e.g. {example})", EXIT_USAGE)
    if path.exists() and not force:
        raise _fail(f"{path}: exists (use --force to overwrite)", EXIT_USAGE)
    if path.exists():  # --force replaces a regular file only (never a FIFO or /dev/null)
        from needlefuse.data._atomic import NotAFileError, check_replaceable

        try:
            check_replaceable(path)
        except NotAFileError as err:
            raise _fail(str(err), EXIT_USAGE) from None
    if path.parent.exists() and not path.parent.is_dir():
        raise _fail(f"{path}: cannot write output ({path.parent} is a file, not a folder)", EXIT_WRITE)
    if not path.parent.is_dir():
        raise _fail(f"{path.parent}: no such folder", EXIT_USAGE)


@app.command(cls=_Command)
def estimate(
    logs: list[Path] = typer.Argument(..., metavar="LOG", help="Logs to run the estimator on."),
    model: str = typer.Option(
        ..., "--model", "-m", metavar="VARIANT",
        help="The variant (model1, model2, model3, kf, kf-us, kf-us-smoothed).",
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", metavar="FILE", help="Results file (HDF5, layout in 'needlefuse docs cli')."
    ),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing results file."),
    config: list[Path] | None = typer.Option(None, "--config", metavar="TUNED.toml", help=_CONFIG_HELP),
) -> None:
    """Per-trial estimates (tip, sigma, loads, final shape) into one HDF5 results file."""
    (name,) = _resolve_models([model], [])
    _check_output(out, force)
    configs = _read_configs(config, [name])
    from needlefuse.model import UnidentifiableError

    from .evaluation import get_variant, write_results

    variant = get_variant(name)
    loaded = _load_logs(list(logs))
    runs = []
    total = sum(len(lg.trials) for lg in loaded)
    with _domain_errors(), _progress("estimating", total) as progress:
        for lg in loaded:
            for trial in lg.trials.values():
                try:
                    runs.append((lg, trial, _run_with(variant, lg.needle, trial, configs)))
                except UnidentifiableError as err:  # a status group in the file, not an exit
                    runs.append((lg, trial, err))
                if progress:
                    progress(len(runs), total)
    for lg, trial, est in runs:
        if isinstance(est, UnidentifiableError):
            _warn(f"{lg.path}: trial {trial.name!r}: {variant.name} unidentifiable: "
                  + " ".join(str(est).split()))
    with _writing(out):  # an OutputError (disk full, read-only, ...): one line, exit 4
        write_results(out, variant, runs)
    _print_out(f"{out}  {variant.name}  {len(runs)} trials")


@app.command(cls=_Command)
def plot(
    logs: list[Path] | None = typer.Argument(
        None, metavar="LOG", help="Logs. Default: the built-in synthetic benchmark."
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", metavar="OUT_DIR", help="Folder for the figures (created if missing)."
    ),
    models: list[str] | None = typer.Option(
        None, "--models", "-m", metavar="LIST",
        help="Comma-separated variants (default: model1,model2,model3).",
    ),
    fmt: str = typer.Option("png", "--format", help="File format: png, pdf or svg."),
    dpi: int = typer.Option(150, "--dpi", help="Resolution, dots per inch (50-1200)."),
    config: list[Path] | None = typer.Option(None, "--config", metavar="TUNED.toml", help=_CONFIG_HELP),
) -> None:
    """Per tissue: tip path (Fig. 7) and final shape with loads (Fig. 8), as PNG, PDF or SVG."""
    _require_folder(out)
    names = _resolve_models(models, ["model1", "model2", "model3"])
    from needlefuse.model import ParameterError, UnidentifiableError

    from ._plots import check_plot_options, plot_stems, plot_tissue
    from .evaluation import get_variant

    def run_or_none(name: str, lg: Any, trial: Any) -> Any:
        try:
            return _run_with(get_variant(name), lg.needle, trial, configs)
        except UnidentifiableError as err:  # drawn as "(no estimate)"
            _warn(f"{lg.path}: trial {trial.name!r}: {name} unidentifiable: "
                  + " ".join(str(err).split()))
            return None

    try:  # before any estimate runs: a bad option fails at once, naming the option
        fmt, dpi = check_plot_options(fmt, dpi)
    except ParameterError as err:
        option = "--dpi" if str(err).startswith("dpi") else "--format"
        raise _fail(f"{option}: {err}", EXIT_USAGE) from None
    configs = _read_configs(config, names)
    paths = list(logs) if logs else _default_logs()
    loaded = _load_logs(paths)
    with _writing(out):
        out.mkdir(parents=True, exist_ok=True)
    by_tissue: dict[str, list[Any]] = {}
    total = sum(len(lg.trials) for lg in loaded)
    with _domain_errors(), _progress("plotting", total) as progress:
        done = 0
        for lg in loaded:
            for trial in lg.trials.values():
                ests = {n: run_or_none(n, lg, trial) for n in names}
                by_tissue.setdefault(trial.tissue, []).append((lg, trial, ests))
                done += 1
                if progress:
                    progress(done, total)
        # unique file names: "gel/160" and "gel_160" never share a file
        stems = plot_stems(list(by_tissue))
        written: list[tuple[Path, str]] = []
        for tissue, runs in by_tissue.items():
            paths = plot_tissue(tissue, runs, out, fmt=fmt, dpi=dpi, stem=stems[tissue])
            written.extend((p, tissue) for p in paths)
    # which tissue went to which file
    _print_out(*(f"{p}  {tissue}" for p, tissue in written))


# -- import and stream (issue 12) ---------------------------------------------------------------
@app.command("import", cls=_Command)
def import_(
    mapping: Path = typer.Argument(
        ..., metavar="MAPPING", help="The TOML mapping (example above; keys: 'needlefuse docs import')."
    ),
    out: Path = typer.Option(..., "--out", "-o", metavar="LOG.h5", help="The log to write (format 1.x)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing log (a regular file only)."),
    strict: bool = typer.Option(
        False, "--strict",
        help="Refuse (exit 3) a recording the needle cannot have produced (e.g. moments in N·mm "
        "declared as N·m), instead of a warning.",
    ),
) -> None:
    r"""CSV, MATLAB (v5, v7.3) or ROS bag recordings -> one validated log, as a TOML mapping says.

    A minimal mapping (paths relative to it; units SI unless given; every key: 'needlefuse docs import'):

    format = "needlefuse-import"
    version = 1
    \[needle]
    length_m = 0.19
    clamp_offset_m = 0.05275
    flexural_rigidity_nm2 = 0.0207
    \[\[trial]]
    name = "t1"
    tissue = "gelatin"
      \[trial.ft]
      source = "t1_ft.csv"     # header row: t,b,fx,fy,fz,mx,my,mz
      time = "t"
      depth = "b"
      wrench = \["fx", "fy", "fz", "mx", "my", "mz"]
      units = { time = "ms", depth = "mm", force = "N", moment = "N.mm" }
      \[trial.us]               # optional: ultrasound detections
      source = "t1_us.csv"
      time = "t"
      z = "z"
      deflection = "y"
      units = { time = "ms", length = "mm" }

    CSV options per section: delimiter = ";" (detected from the header when absent),
    decimal = "," (decimal commas), units_row = true (skip a units row under the header).
    Cells are ASCII decimals; blank or nan is NaN. A recording above what the needle can
    carry before yielding (a unit mistake?) is a warning, or an error with --strict."""
    _check_output(out, force, "log.h5")
    from needlefuse.data import import_to_file
    from needlefuse.data._atomic import check_replaceable

    with _domain_errors():
        check_replaceable(out)  # --force replaces a regular file only (never a FIFO or /dev/null)
        try:
            log = import_to_file(mapping, out, strict=strict, warn=_warn)
        except MemoryError:
            raise _fail(f"{mapping}: input too large (out of memory)", EXIT_DATA) from None
    n_ft = sum(len(t.ft) for t in log.trials.values())
    _print_out(f"{out}  {len(log.trials)} trials  {n_ft} force/torque samples")


@app.command(cls=_Command)
def stream(
    needle: Path = typer.Option(
        ..., "--needle", metavar="LOG_OR_MAPPING", help="A log (.h5) or mapping (.toml) giving the needle."
    ),
    variant: str = typer.Option(
        "kf-us", "--variant", metavar="VARIANT", help="The online variant: kf-us or kf."
    ),
    source: str = typer.Option(
        "-", "--in", metavar="IN", help="udp://HOST:PORT to listen on, or - (stdin; the default)."
    ),
    sink: str = typer.Option("-", "--out", metavar="OUT", help="udp://HOST:PORT to send to, or - (stdout)."),
    planes: int | None = typer.Option(
        None, "--planes", min=1, max=2, metavar="1|2",
        help="1: the planar filter (default, as OnlineEstimator); 2: both planes, messages' roll "
        "honoured, tip_x_m estimated (default when --needle is a log with roll or x detections, "
        "or with --template-gap-mm).",
    ),
    config: list[Path] | None = typer.Option(None, "--config", metavar="TUNED.toml", help=_CONFIG_HELP),
    template_gap_mm: float | None = typer.Option(
        None, "--template-gap-mm", min=0.0, metavar="MM",
        help="A grid template this far in front of the tissue (ft messages may carry template_force).",
    ),
    ft_horizon_s: float = typer.Option(
        60.0, "--ft-horizon-s", metavar="S",
        help="Refuse an ft message more than S seconds after the previous one (a wrong clock); "
        'a new trial or a long pause starts with {"type": "reset"}.',
    ),
    view: bool = typer.Option(False, "--view", help="Serve a live view in the browser (needlefuse\\[view])."),
    view_host: str = typer.Option("127.0.0.1", "--view-host", metavar="HOST",
                                  help="The live view's address."),
    view_port: int = typer.Option(5006, "--view-port", min=0, max=65535, metavar="N",
                                  help="The live view's port."),
) -> None:
    """Live estimates: JSON messages in, one reply per message out (protocol 1).

    The messages are described in 'needlefuse docs stream'.

    Ends at EOF (stdin) or on SIGINT/SIGTERM with a one-line summary on stderr."""
    from ._streaming import open_endpoints, read_stream_needle, serve

    # typer's min=0.0 lets inf through (nan fails it); inf is a bad option, not bad data
    if template_gap_mm is not None and not math.isfinite(template_gap_mm):
        raise _fail(f"--template-gap-mm: must be a finite distance >= 0 mm, got {template_gap_mm:g}",
                    EXIT_USAGE)
    if not (math.isfinite(ft_horizon_s) and ft_horizon_s > 0):
        raise _fail(f"--ft-horizon-s: must be a finite time > 0 s, got {ft_horizon_s:g}", EXIT_USAGE)
    if planes == 1 and template_gap_mm is not None:
        raise _fail("--template-gap-mm needs both planes: drop --planes 1 (or give --planes 2)", EXIT_USAGE)
    configs = _read_configs(config, [variant])
    with _domain_errors():
        needle_obj, two_planes = read_stream_needle(needle)
        if planes is None:
            planes = 2 if two_planes or template_gap_mm is not None else 1
        gap_m = None if template_gap_mm is None else template_gap_mm / 1e3
        tap = None
        if view:
            try:
                from ._view import attach_stream_view
            except ImportError:
                raise _fail("needlefuse view needs the view extra: pip install 'needlefuse[view]'",
                            EXIT_USAGE) from None
            tap = attach_stream_view(host=view_host, port=view_port, needle=needle_obj, variant=variant,
                                     planes=planes, template_gap_m=gap_m)
        try:
            try:
                endpoints = open_endpoints(source, sink)
            except OSError as err:  # e.g. the port is taken
                raise _fail(f"{source} -> {sink}: {err.strerror or err}", EXIT_USAGE) from None
            view_note = "" if tap is None else f", view {tap.url}"
            ready = f"stream: ready ({variant}, planes {planes}), in {source}, out {sink}{view_note}"
            try:
                summary = serve(needle_obj, variant, *endpoints, planes=planes, config=configs.get(variant),
                                template_gap_m=gap_m, ft_horizon_s=ft_horizon_s, tap=tap,
                                on_ready=lambda: _err_line(ready))
            except OSError as err:  # stdout closed or full
                raise _stdout_failed(err) from None
        finally:
            if tap is not None:
                tap.close()
    _err_line(summary.line())


# -- the live view (issue 21) -------------------------------------------------------------------
@app.command(cls=_Command)
def view(
    log: Path = typer.Argument(..., metavar="LOG", help="The log to replay (.h5)."),
    trial_name: str | None = typer.Option(
        None, "--trial", metavar="NAME", help="The trial to replay (default: the log's first)."
    ),
    variant: str = typer.Option("kf-us", "--variant", metavar="kf-us|kf", help="The online variant."),
    config: list[Path] | None = typer.Option(None, "--config", metavar="TUNED.toml", help=_CONFIG_HELP),
    speed: float = typer.Option(1.0, "--speed", metavar="X", help="Replay at real time x X (> 0)."),
    host: str = typer.Option(
        "127.0.0.1", "--host", metavar="HOST",
        help="Address to serve on (default: this machine only; the page has no authentication).",
    ),
    port: int = typer.Option(5006, "--port", min=0, max=65535, metavar="N", help="Port (0: a free one)."),
    refresh_hz: float = typer.Option(
        10.0, "--refresh-hz", min=1.0, max=50.0, metavar="HZ",
        help="Page redraws per second (lower it for a slow browser machine).",
    ),
) -> None:
    """Replay a log through the online estimator and show it live in the browser (docs/view.md).

    Needs needlefuse[view].  The URL is printed on stderr when the page is ready;
    after the replay the page keeps the whole trace until Ctrl-C (exit 0)."""
    import signal
    import threading

    if variant not in ("kf-us", "kf"):
        raise _fail(f"--variant: expected kf-us or kf, got {variant!r}", EXIT_USAGE)
    if not (math.isfinite(speed) and speed > 0):
        raise _fail(f"--speed: must be a finite factor > 0, got {speed:g}", EXIT_USAGE)
    from ._view import ReplaySummary, attach_stream_view, replay_log

    configs = _read_configs(config, [variant])
    (lg,) = _load_logs([log])
    if not lg.trials:
        raise _fail(f"{log}: the log has no trial", EXIT_DATA)
    name = trial_name if trial_name is not None else next(iter(lg.trials))
    if name not in lg.trials:
        raise _fail(f"--trial: {log} has no trial {name!r} (it has {', '.join(lg.trials)})", EXIT_USAGE)
    trial = lg.trials[name]
    from needlefuse.fusion import OnlineEstimator

    # as the evaluation's filters: both planes for format 1.1 content, planar (bit-identical) for 1.0
    planes = 2 if trial.is_format_1_1 else 1
    with _domain_errors():
        est = OnlineEstimator(lg.needle, variant, config=configs.get(variant), planes=planes,
                              template_gap_m=trial.template_gap_m)
        if host not in ("127.0.0.1", "localhost", "::1"):
            _warn(f"--host {host}: the view has no authentication: anyone who can reach "
                  f"{host}:{port} can watch this insertion")
        page = attach_stream_view(host=host, port=port, needle=lg.needle, variant=variant, planes=planes,
                                  template_gap_m=trial.template_gap_m,
                                  _replay={"log": str(log), "trial": name, "speed": speed},
                                  _refresh_hz=refresh_hz)
    stop = threading.Event()
    summary = ReplaySummary(total=len(trial.ft))
    failed: list[BaseException] = []

    def run() -> None:
        try:
            replay_log(trial, est, page, speed=speed, stop=stop, summary=summary)
        except BaseException as err:  # noqa: BLE001 - reported by the main thread
            failed.append(err)

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        _err_line(f"view: ready at {page.url} ({log}, trial {name!r}, {variant}, x{speed:g}; the replay "
                  "starts when a browser shows the page; Ctrl-C stops)")
        worker = threading.Thread(target=run, name="needlefuse-view-replay", daemon=True)
        worker.start()
        while worker.is_alive() and not stop.wait(0.2):
            pass
        worker.join()
        if failed:
            raise failed[0]
        if not stop.is_set():
            _err_line(f"view: replay finished ({summary.samples} samples); the page keeps the trace "
                      "until Ctrl-C")
            while not stop.wait(0.5):
                pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        page.close()
    _err_line(summary.line(page.url))


#: ``tune --variant`` and ``--objective`` values, checked before the layers load
#: (copies of ``cli/evaluation/_tune.py``'s TUNABLE and OBJECTIVES; ``tune`` asserts they agree).
_TUNABLE = ("kf", "kf-us")
_OBJECTIVES = ("innovations", "mae")


@app.command(cls=_Command)
def tune(
    logs: list[Path] = typer.Argument(..., metavar="LOG...", help="Logs to tune on."),
    variant: str = typer.Option(..., "--variant", metavar="kf|kf-us", help="The filter variant to tune."),
    out: Path = typer.Option(
        ..., "--out", "-o", metavar="TUNED.toml", help="Where to write the tuned configuration."
    ),
    objective: str = typer.Option(
        "innovations", "--objective", metavar="innovations|mae",
        help="innovations: likelihood of the ultrasound detections' prediction errors (no reference "
        "needed); mae: tip MAE against the logs' reference (optimistic).",
    ),
    jobs: int | None = typer.Option(
        None, "--jobs", "-j", min=1, metavar="N", help="Worker processes (default: one per CPU)."
    ),
    scheduler: str | None = typer.Option(
        None, "--scheduler", metavar="ADDRESS",
        help="Run on a Dask cluster (tcp://host:8786); needs needlefuse\\[dask].",
    ),
    max_evaluations: int = typer.Option(
        200, "--max-evaluations", min=1, metavar="N",
        help="Objective evaluations allowed, the start included (a hard limit)."
    ),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing TUNED.toml."),
) -> None:
    """Tune the filter's noise parameters on a lab's own logs; write them as TOML.

    The tuned fields, the objectives and the file are described in 'needlefuse docs tuning'.
    Use the file with --config on evaluate, estimate, plot and stream."""
    # the options first, before the layers load: a usage error is instant
    if variant not in _TUNABLE:
        raise _fail(f"--variant: expected one of {', '.join(_TUNABLE)}, got {variant!r}", EXIT_USAGE)
    if objective not in _OBJECTIVES:
        raise _fail(f"--objective: expected one of {', '.join(_OBJECTIVES)}, got {objective!r}", EXIT_USAGE)
    if out.suffix.lower() != ".toml":
        raise _fail(f"{out}: --out takes a .toml file name", EXIT_USAGE)
    _check_output(out, force, "tuned.toml")
    from needlefuse.data._atomic import atomic_output
    from needlefuse.fusion import VARIANT_CONFIGS, config_to_toml

    from .evaluation import evaluate_logs
    from .evaluation._tune import OBJECTIVES, TUNABLE, tune_logs

    assert tuple(TUNABLE) == _TUNABLE and tuple(OBJECTIVES) == _OBJECTIVES  # the light copies below
    loaded = _load_logs(list(logs))
    with _domain_errors(), _progress("tuning", max_evaluations) as progress:
        cap = max_evaluations
        step = None if progress is None else (lambda k, _v: progress(min(k, cap), cap))
        result = tune_logs(loaded, variant, objective=objective, jobs=jobs, scheduler=scheduler,
                           max_evaluations=max_evaluations, progress=step)
    with _domain_errors():
        # before/after on the same logs: what the change does where references exist
        before = evaluate_logs(loaded, [variant], depths_mm=(), configs={variant: VARIANT_CONFIGS[variant]})
        after = evaluate_logs(loaded, [variant], depths_mm=(), configs={variant: result.config})
    from .evaluation._evaluation import _sha256, _version

    tuning = {
        "objective": objective,
        "value_before": result.initial_value,
        "value_after": result.value,
        "terms": result.n_terms,
        "evaluations": result.evaluations,
        "converged": result.converged,
        "tuned": [p.name for p in result.params],
        "logs": [{"file": str(p), "sha256": _sha256(str(p)) or ""} for p in logs],
    }
    text = config_to_toml(result.config, variant, tuning=tuning, version=_version())
    with _writing(out), atomic_output(out, suffix=".toml.tmp") as tmp:
        tmp.write_text(text, encoding="utf-8")
    from ._render_tune import tuning_table

    _print_out(tuning_table(result, before, after), plain=False)
    _print_out(f"{out}  {variant}  {result.evaluations} evaluations"
               + ("" if result.converged else f" (optimiser: {result.message})"))


@app.command("docs", cls=_Command)
def docs_(
    topic: str | None = typer.Argument(
        None, metavar="[TOPIC]", help="A page, e.g. stream, import, tutorial (none: list them)."
    ),
) -> None:
    """The documentation, shipped with the package: list the topics, or print one (Markdown).

    Every page the help texts point at is here, e.g. 'needlefuse docs stream'."""
    from ._docs import read_topic, topics

    if topic is None:
        known = topics()
        width = max(map(len, known))
        _print_out(*(f"{name:<{width}}  {title}" for name, title in known.items()),
                   "", "needlefuse docs TOPIC prints one.")
        return
    try:
        text = read_topic(topic)
    except KeyError as err:
        raise _fail(str(err.args[0]), EXIT_USAGE) from None
    _write_out(text if text.endswith("\n") else text + "\n")


def main() -> None:
    """Console-script entry point: no traceback for unexpected errors unless --debug."""
    _startup.running()  # from here on Ctrl-C unwinds (temporary files removed), then exit 130
    sys.unraisablehook = _quiet_unraisable  # also for h5py objects freed at exit
    try:
        app()
    except SystemExit as done:
        if done.code == EXIT_WRITE:
            # after a failed write h5py may hold a broken file that the HDF5 library's
            # exit handler would crash on (segfault): leave without it
            _flush_and_exit(EXIT_WRITE)
        raise
    except (KeyboardInterrupt, Interrupted):
        _interrupted()
    except Exception as err:  # noqa: BLE001 - the last line of defence
        if _state["debug"] or "--debug" in sys.argv[1:]:
            raise
        _err_line(f"internal error: {type(err).__name__}: {err} (run with --debug for the traceback)")
        raise SystemExit(EXIT_INTERNAL) from None


def _flush_and_exit(code: int) -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)
