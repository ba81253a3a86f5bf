"""The ``needlefuse`` command line.

Command functions stay thin: they parse options, call library code, render
results on stdout and turn domain errors into one line on stderr and an exit
code (see :data:`EXIT_CODES`).
"""

from __future__ import annotations

import json
import sys
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from typer.core import TyperCommand, TyperGroup

# Start-up stays light (``needlefuse --help`` well under 0.5 s): numpy, scipy,
# numba, h5py, matplotlib and the model/data/fusion layers are imported inside
# the commands that need them, never at module level.

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_DATA = 3
EXIT_CODES = {
    EXIT_OK: "success",
    EXIT_INTERNAL: "internal error (a bug: please report it; --debug shows the traceback)",
    EXIT_USAGE: "usage error (bad option or argument, output exists without --force)",
    EXIT_DATA: "bad input data (a log that is missing, unreadable or not valid format 1.x)",
}

_EXIT_HELP = "Exit codes: " + "; ".join(f"{k} {v.split(' (')[0]}" for k, v in EXIT_CODES.items()) + "."

#: Where the metrics, the JSON reports and their fields are defined.
_EVALUATION_DOC = "docs/evaluation.md"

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
    return f"error: {message}{where}"


class _Command(TyperCommand):
    """A command whose flags show no type in the help."""

    def get_params(self, ctx: Any) -> list[Any]:
        return _hide_flag_types(super().get_params(ctx))


class _Group(TyperGroup):
    """The ``needlefuse`` group: usage errors are one ``error: ...`` line on stderr, exit 2.

    Click (bundled with typer) would print a boxed panel; here the app runs
    with ``standalone_mode=False`` and formats the exceptions itself, for
    :func:`main` and for ``CliRunner`` alike.
    """

    def get_params(self, ctx: Any) -> list[Any]:
        return _hide_flag_types(super().get_params(ctx))

    def main(self, args: Sequence[str] | None = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True,
             windows_expand_args: bool = True, **kwargs: Any) -> Any:
        a = (prog_name, complete_var)
        kwargs["windows_expand_args"] = windows_expand_args
        if not standalone_mode:
            return super().main(args, *a, standalone_mode=False, **kwargs)
        from typer._click.exceptions import ClickException, NoArgsIsHelpError  # typer bundles click
        from typer.exceptions import Abort

        try:
            rv = super().main(args, *a, standalone_mode=False, **kwargs)
        except NoArgsIsHelpError as err:
            # the help is already printed (rich) or in the message (plain)
            if err.format_message().strip():
                sys.stdout.write(err.format_message().rstrip() + "\n")
            sys.exit(EXIT_OK)
        except ClickException as err:
            sys.stderr.write(_usage_error(err) + "\n")
            sys.exit(err.exit_code if err.exit_code != 1 else EXIT_USAGE)
        except Abort:
            sys.stderr.write("aborted\n")
            sys.exit(130)
        sys.exit(rv if isinstance(rv, int) else EXIT_OK)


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
    return Console(stderr=True, highlight=False, soft_wrap=True)


def _stdout() -> Console:
    # a pipe or file gets 120 columns rather than rich's 80, so tables do not wrap
    width = None if sys.stdout.isatty() else 120
    return Console(highlight=False, soft_wrap=False, width=width)


def _fail(message: str, code: int) -> typer.Exit:
    # one line, no markup interpretation of file names
    _stderr().print(f"error: {message}", markup=False)
    return typer.Exit(code)


@contextmanager
def _domain_errors() -> Iterator[None]:
    """Library errors become one stderr line: a bad parameter exits 2, anything else exits 3.

    :class:`~needlefuse.model.ParameterError` (a bad option value) is a usage
    error; :class:`~needlefuse.model.DataError` (``LogFormatError`` included)
    and every other :class:`~needlefuse.model.NeedlefuseError` is bad input data.
    With ``--debug`` the traceback comes first; the exit code stays the same.
    """
    from needlefuse.model import NeedlefuseError, ParameterError

    try:
        yield
    except NeedlefuseError as err:
        if _state["debug"]:
            traceback.print_exc(file=sys.stderr)
        code = EXIT_USAGE if isinstance(err, ParameterError) else EXIT_DATA
        raise _fail(" ".join(str(err).splitlines()) or type(err).__name__, code) from None


def _warn(message: str) -> None:
    _stderr().print(f"warning: {message}", markup=False)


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
        None, "--tissue", "-t", help="Tissue preset (repeatable). Default: all presets."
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
) -> None:
    """Simulate insertion experiments: one log per tissue, OUT_DIR/<tissue>.h5."""
    from needlefuse.data import (
        TISSUES,
        InsertionProtocol,
        SensorModel,
        paper_needle,
        simulate_log,
        write_log,
    )

    free_mm = paper_needle().length_m * 1e3
    if final_depth_mm >= free_mm:
        raise _fail(
            f"--final-depth-mm: {final_depth_mm:g} mm is not less than the needle's free length "
            f"{free_mm:g} mm",
            EXIT_USAGE,
        )
    names = _split_csv(tissue) or list(TISSUES)
    unknown = [n for n in names if n not in TISSUES]
    if unknown:
        raise _fail(f"unknown tissue {unknown[0]!r}; known: {', '.join(TISSUES)}", EXIT_USAGE)
    _require_folder(out_dir)
    targets = [out_dir / f"{n}.h5" for n in names]
    existing = [p for p in targets if p.exists()]
    if existing and not force:
        raise _fail(f"{existing[0]}: exists (use --force to overwrite)", EXIT_USAGE)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise _fail(f"{out_dir}: cannot create folder ({err.strerror})", EXIT_USAGE) from None
    sensors = SensorModel(us_rate_hz=us_rate_hz) if us_rate_hz > 0 else SensorModel(include_us=False)
    protocol = InsertionProtocol(final_depth_m=final_depth_mm / 1e3)
    with _domain_errors(), _progress("simulating", len(names) * trials) as progress:
        for k, (name, path) in enumerate(zip(names, targets)):
            step = None if progress is None else (lambda done, _n, k=k: progress(k * trials + done, _n))
            log = simulate_log(
                name, n_trials=trials, seed=seed, sensors=sensors, protocol=protocol, progress=step
            )
            write_log(log, path)
    out = _stdout()  # after the bar: result lines never mix with it
    for name, path in zip(names, targets):
        out.print(f"{path}  {name}  {trials} trials", markup=False)


@app.command(cls=_Command)
def check(
    logs: list[Path] = typer.Argument(..., metavar="LOG", help="Log files to validate."),
) -> None:
    """Validate logs against format 1.x: exit 0 if all are valid, else 3 (one line per bad file).

    A valid log that cannot be evaluated (e.g. a trial whose force/torque
    rows are all dropped) gets a warning line on stderr; the exit code stays 0."""
    from needlefuse.data import LogFormatError, read_log

    out, err = _stdout(), _stderr()
    bad = 0
    for path in logs:
        try:
            log = read_log(path)
        except LogFormatError as e:
            bad += 1
            err.print(f"invalid: {e}", markup=False)
            continue
        tissues = sorted({t.tissue for t in log.trials.values()})
        n_ft = sum(len(t.ft) for t in log.trials.values())
        out.print(
            f"ok: {path}: format {log.format_version}, {len(log.trials)} trials, "
            f"{n_ft} force/torque samples, tissues: {', '.join(tissues)}",
            markup=False,
        )
        for t in log.trials.values():
            if not t.ft.valid.any():
                _warn(f"{path}: /trials/{t.name}: no usable force/torque sample (every wrench row is NaN)")
    if bad:
        raise typer.Exit(EXIT_DATA)


def _emit(report: Any, as_json: bool, tables: list[Any], *, timing: bool = True) -> None:
    """Warnings on stderr; the JSON report or the rich tables on stdout."""
    for w in report.warnings:
        _warn(w)
    if as_json:
        doc = report.to_json() if timing else report.to_json(timing=False)
        sys.stdout.write(json.dumps(doc, indent=2) + "\n")
        return
    out = _stdout()
    for table in tables:
        out.print(table)


def _resolve_models(models: list[str] | None, default: list[str]) -> list[str]:
    from .evaluation import VARIANTS

    names = _split_csv(models) or default
    for n in names:
        if n not in VARIANTS:
            raise _fail(f"unknown model {n!r}; known: {', '.join(VARIANTS)}", EXIT_USAGE)
    return list(dict.fromkeys(names))


def _load_logs(paths: list[Path]) -> list[Any]:
    from needlefuse.data import read_log

    with _domain_errors():
        return [read_log(p) for p in paths]


def _default_logs() -> list[Path]:
    from .evaluation import BENCHMARK_TRIALS, benchmark_cached, benchmark_dir, benchmark_logs

    if not benchmark_cached():
        _stderr().print(
            f"simulating the built-in benchmark once (cached in {benchmark_dir()}) ...",
            markup=False,
        )
    with _domain_errors(), _progress("simulating benchmark", BENCHMARK_TRIALS) as progress:
        return benchmark_logs(progress=progress)


_JSON_HELP = f"Print the JSON report only (layout in {_EVALUATION_DOC})."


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
        help="Comma-separated t-test depths in mm (default 34.5,69,103.5,138).",
    ),
    jobs: int = typer.Option(
        1, "--jobs", "-j", min=1, metavar="N", help="Files in parallel (worker processes)."
    ),
    no_timing: bool = typer.Option(
        False, "--no-timing", help="Leave the timing block out of the JSON report (byte-stable output)."
    ),
) -> None:
    """Tip-path errors per estimator variant and tissue (the paper's Tables II-III).

    Variants: model1, model2, model3 (the paper's closed forms), kf (Kalman
    filter, force/torque only), kf-us (with ultrasound, online replay),
    kf-us-smoothed (offline RTS smoother).  The metrics and the JSON report
    are defined in docs/evaluation.md."""
    from ._render import evaluation_tables
    from .evaluation import DEFAULT_TTEST_DEPTHS_MM, evaluate_logs

    names = _resolve_models(models, ["model1", "model2", "model3"])
    depths_mm: tuple[float, ...] = DEFAULT_TTEST_DEPTHS_MM
    if depths:
        try:
            depths_mm = tuple(float(x) for x in depths.split(",") if x.strip())
        except ValueError:
            raise _fail(f"--depths: not a comma-separated list of numbers: {depths!r}", EXIT_USAGE) from None
    paths = list(logs) if logs else _default_logs()
    with _domain_errors(), _progress("evaluating", len(paths)) as progress:
        # paths, not loaded logs: each file is read where it is evaluated (a
        # worker process with --jobs)
        report = evaluate_logs(paths, names, depths_mm=depths_mm, progress=progress, jobs=jobs)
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

    The fit and its JSON report are defined in docs/evaluation.md."""
    from ._render import identification_table
    from .evaluation import identify_logs

    paths = list(logs) if logs else _default_logs()
    loaded = _load_logs(paths)
    with _domain_errors():
        report = identify_logs(loaded, max_order=max_order)
    if not report.results:
        raise _fail("no trial has a reference shape snapshot: nothing to identify", EXIT_DATA)
    _emit(report, as_json, [identification_table(report)])


def _check_output(path: Path, force: bool) -> None:
    if path.is_dir():
        raise _fail(f"{path}: is a directory; --out takes a results file name (e.g. results.h5)", EXIT_USAGE)
    if path.exists() and not force:
        raise _fail(f"{path}: exists (use --force to overwrite)", EXIT_USAGE)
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
        ..., "--out", "-o", metavar="FILE", help="Results file (HDF5, layout in docs/cli.md)."
    ),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing results file."),
) -> None:
    """Per-trial estimates (tip, sigma, loads, final shape) into one HDF5 results file."""
    from .evaluation import get_variant, write_results

    (name,) = _resolve_models([model], [])
    variant = get_variant(name)
    _check_output(out, force)
    loaded = _load_logs(list(logs))
    runs = []
    total = sum(len(lg.trials) for lg in loaded)
    with _domain_errors(), _progress("estimating", total) as progress:
        for lg in loaded:
            for trial in lg.trials.values():
                runs.append((lg, trial, variant.run(lg.needle, trial)))
                if progress:
                    progress(len(runs), total)
    try:
        write_results(out, variant, runs)
    except OSError as e:
        raise _fail(f"{out}: cannot write ({e.strerror or e})", EXIT_USAGE) from None
    _stdout().print(f"{out}  {variant.name}  {len(runs)} trials", markup=False)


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
) -> None:
    """Per tissue: tip path (Fig. 7) and final shape with loads (Fig. 8), as PNG, PDF or SVG."""
    _require_folder(out)
    from ._plots import check_plot_options, plot_tissue
    from .evaluation import get_variant

    with _domain_errors():  # before any estimate runs: a bad option fails at once
        fmt, dpi = check_plot_options(fmt, dpi)
    names = _resolve_models(models, ["model1", "model2", "model3"])
    paths = list(logs) if logs else _default_logs()
    loaded = _load_logs(paths)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _fail(f"{out}: cannot create folder ({e.strerror})", EXIT_USAGE) from None
    by_tissue: dict[str, list[Any]] = {}
    total = sum(len(lg.trials) for lg in loaded)
    with _domain_errors(), _progress("plotting", total) as progress:
        done = 0
        for lg in loaded:
            for trial in lg.trials.values():
                ests = {n: get_variant(n).run(lg.needle, trial) for n in names}
                by_tissue.setdefault(trial.tissue, []).append((lg, trial, ests))
                done += 1
                if progress:
                    progress(done, total)
        written = []
        for tissue, runs in by_tissue.items():
            written.extend(plot_tissue(tissue, runs, out, fmt=fmt, dpi=dpi))
    o = _stdout()
    for p in written:
        o.print(str(p), markup=False)


def main() -> None:
    """Console-script entry point: no traceback for unexpected errors unless --debug."""
    try:
        app()
    except SystemExit:
        raise
    except KeyboardInterrupt:
        _stderr().print("interrupted", markup=False)
        raise SystemExit(130) from None
    except Exception as err:  # noqa: BLE001 - the last line of defence
        if _state["debug"] or "--debug" in sys.argv[1:]:
            raise
        _stderr().print(
            f"internal error: {type(err).__name__}: {err} (run with --debug for the traceback)",
            markup=False,
        )
        raise SystemExit(EXIT_INTERNAL) from None
