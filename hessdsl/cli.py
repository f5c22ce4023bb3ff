"""The `hess` command: argument parsing and rendering only; all work goes through the API.

Exit codes: 0 success, 1 user error (rendered diagnostics), 2 bad command line,
70 internal error (a bug: rerun with --debug for the traceback), 130 interrupted.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import shlex
import sys
import time
import traceback

from hessdsl import __version__
from hessdsl.diagnostics import Diagnostic, HessError, SourceCache, Span, render_all

EXIT_USER, EXIT_INTERNAL, EXIT_INTERRUPTED = 1, 70, 130


def _rrd_designs(text: str) -> str | list[float]:
    """--rrd-designs: 'all', 'optimum' or a γ range/list."""
    if text in ("all", "optimum"):
        return text
    try:
        return _parse_range(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(
            f"'{text}' is not optimum, all, a γ range start:step:stop or a list a,b,c") from None


def _parse_range(text: str) -> list[float]:
    """'0.3:0.05:0.6' (inclusive) or '0.1,0.5,0.9' or '0.64'."""
    try:
        if ":" in text:
            parts = [float(x) for x in text.split(":")]
            if len(parts) != 3:
                raise ValueError
            a, step, b = parts
            if step <= 0 or b < a:
                raise ValueError
            n = int(round((b - a) / step)) + 1
            if a + (n - 1) * step > b + 1e-9 * max(1.0, abs(b)):
                n -= 1
            if n > 1_000_000:
                raise argparse.ArgumentTypeError(f"{n} points: the limit is 1 000 000")
            values = [round(a + i * step, 12) for i in range(n)]
        else:
            values = [float(x) for x in text.split(",")]
        if not all(math.isfinite(v) for v in values):
            raise ValueError
        return values
    except (ValueError, OverflowError):
        raise argparse.ArgumentTypeError(
            f"'{text}' is not a range start:step:stop (step > 0) or a list a,b,c") from None


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hess", description="Design hybrid energy storage systems "
                                "of electric vehicles from .hess models.")
    p.add_argument("--version", action="version", version=f"hessdsl {__version__}")
    p.add_argument("--debug", action="store_true", help="show Python tracebacks of internal "
                                                        "errors")
    sub = p.add_subparsers(dest="command", required=True)

    def which_study(sp):
        sp.add_argument("--name", dest="study_name", metavar="STUDY",
                        help="which study of the file (default: the last one)")

    def common(sp):
        sp.add_argument("--lib", action="append", default=[], metavar="DIR",
                        help="extra library root (also HESS_PATH)")
        sp.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help=argparse.SUPPRESS)

    c = sub.add_parser("check", help="parse, elaborate, unit-check and sort .hess files")
    c.add_argument("files", nargs="+")
    c.add_argument("--compile", action="store_true",
                   help="also run each study's compile stage, as `hess run` does (SymPy, or "
                        "the code cache): its refusals are reported at the user's line")
    common(c)

    ls = sub.add_parser("lsp", help="the language server for editors (stdio; docs/editors.md)")
    common(ls)

    fm = sub.add_parser("fmt", help="rewrite .hess files in the canonical layout (comments "
                                    "kept)")
    fm.add_argument("files", nargs="+", help="files to rewrite; - formats standard input to "
                                             "standard output (for editors)")
    fm.add_argument("--check", action="store_true",
                    help="change nothing; exit 1 when a file is not in the canonical layout")

    r = sub.add_parser("run", help="run a study: γ sweep × cell pairs, PMP power split")
    r.add_argument("study")
    r.add_argument("--objective", metavar="NAME",
                   help="minimise another objective the topology declares (e.g. tco) instead "
                        "of the study's")
    r.add_argument("--gamma", type=_parse_range, metavar="A:STEP:B",
                   help="override the study's γ grid")
    which_study(r)
    r.add_argument("--minimiser", choices=("auto", "numeric"), default="auto",
                   help="per-step minimiser: the closed form where SymPy finds one (auto), or "
                        "the numeric one for every objective (to check it against the other)")
    r.add_argument("--method", choices=("pmp", "dp"), default="pmp",
                   help="power split: PMP (default) or dynamic programming over the SoC of the "
                        "sustained store, a "
                        "global reference for the energy objectives (docs/optimality.md)")
    r.add_argument("--executor", choices=("local", "dask"),
                   help="where the design chunks are solved: in this process (local, the "
                        "default) or on a Dask cluster (docs/executors.md)")
    r.add_argument("--scheduler", metavar="ADDRESS",
                   help="with --executor dask: an existing scheduler (tcp://host:8786); "
                        "default a local cluster with one worker per core")
    r.add_argument("--all", action="store_true", help="also print a per-γ table")
    r.add_argument("--json", metavar="FILE", help="write results (results-json contract)")
    r.add_argument("--csv", metavar="FILE", help="write one CSV row per design point")
    r.add_argument("--traces", metavar="DIR", help="write per-design time traces (CSV)")
    r.add_argument("--parquet", metavar="FILE", help="write one row per design point (Parquet; "
                                                     "the columns of the JSON contract)")
    r.add_argument("--traces-parquet", metavar="DIR",
                   help="write per-design time traces (Parquet, one file per design)")
    r.add_argument("--quiet", action="store_true", help="no tables on stdout")
    r.add_argument("--rrd", metavar="FILE", help="write a Rerun recording (the designs' "
                                                 "time traces, the sweep summary)")
    r.add_argument("--rrd-designs", type=_rrd_designs,
                   metavar="optimum|all|A:STEP:B",
                   help="designs whose traces go into the --rrd recording: all (default), "
                        "each pair's optimum, or those at the given γ (a range or a,b,c)")
    common(r)

    t = sub.add_parser("tui", help="interactive terminal view: live sweep, traces, outputs")
    t.add_argument("study", nargs="?", help="study file (default: pick one)")
    t.add_argument("--objective", metavar="NAME", help="an objective the topology declares")
    t.add_argument("--gamma", type=_parse_range, metavar="A:STEP:B")
    which_study(t)
    t.add_argument("--out", default=".", metavar="DIR", help="folder for JSON, .rrd, figures")
    common(t)

    rp = sub.add_parser("replay", help="open a .rrd recording in the Rerun viewer")
    rp.add_argument("recording")

    f = sub.add_parser("figures", help="write the paper's figures (PNG and SVG)")
    f.add_argument("study")
    f.add_argument("--out", default="figures", metavar="DIR")
    f.add_argument("--objective", metavar="NAME", help="an objective the topology declares")
    f.add_argument("--gamma", type=_parse_range, metavar="A:STEP:B")
    which_study(f)
    common(f)

    fp = sub.add_parser("fit", fromfile_prefix_chars="@",
                        help="identify a cell's parameters from data and write a .hess "
                             "cell model",
                        description="Fit the chosen parameters of a cell class to data files "
                                    "whose columns are named after the cell's variables "
                                    "(time [s], inputs such as I [A], states such as It [A*h], "
                                    "the measured V [V]), by least squares over the cell's own "
                                    "equations, and write a .hess cell extending it; refuse "
                                    "when the data do not determine the parameters. A "
                                    "cell's tables (--table) are written from points, "
                                    "resampled on a grid, not fitted (docs/fit.md). Options "
                                    "can be kept in a fit file: "
                                    "hess fit @cell.fit (shell words, # comments).")
    fp.convert_arg_line_to_args = _fit_file_line
    fp.add_argument("data", nargs="*", metavar="DATA.csv",
                    help="data files to fit to (none when only --table is given)")
    fp.add_argument("--base", required=True, metavar="CLASS",
                    help="cell class whose equations are fitted and extended, e.g. "
                         "MyCells.Thevenin")
    fp.add_argument("--fit", default=[], metavar="P1,P2,…", type=_names,
                    help="the parameters to fit (the others keep their values); none when "
                         "the cell is only tables from points (--table)")
    fp.add_argument("--name", required=True, help="name of the cell model to write")
    fp.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="a parameter's value, e.g. --set 'Q=5 [A*h]' (a fitted one: its start "
                         "value); repeatable")
    fp.add_argument("--like", metavar="CLASS", help="copy the modifiers of this cell of the "
                                                    "base class (printed)")
    fp.add_argument("--out", metavar="FILE.hess", help="where to write the cell (default "
                                                       "NAME.hess)")
    fp.add_argument("--description", metavar="TEXT", help="start of the model's description")
    fp.add_argument("--check", action="append", default=[], metavar="DATA.csv",
                    help="a data file the fitted model is compared with, not fitted to "
                         "(repeatable)")
    fp.add_argument("--plot", metavar="DIR", help="write data vs model per data set as PNG")
    fp.add_argument("--table", action="append", default=[], metavar="VALUES=POINTS.csv",
                    help="write the table parameter VALUES of the cell (e.g. ocv, or ocv and "
                         "r of Cells.TableCell over SoC and T) from the points in the file, "
                         "resampled on an even grid, not fitted (repeatable)")
    common(fp)
    return p


def _fit_file_line(line: str) -> list[str]:
    """A line of a fit file (`hess fit @cell.fit`): shell words, '#' starts a comment."""
    return shlex.split(line, comments=True)


def _names(text: str) -> list[str]:
    """--fit R0,R1,C1."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError("give the parameters to fit, e.g. --fit R0,R1,C1")
    return names


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    sources = SourceCache()
    try:
        if args.command == "check":
            return _check(args, sources)
        if args.command == "lsp":
            from hessdsl.lsp.server import serve  # pygls: only the language server loads it

            return serve(args.lib)
        if args.command == "fmt":
            return _fmt(args, sources)
        if args.command == "run":
            return _run(args)
        if args.command == "tui":
            return _tui(args)
        if args.command == "replay":
            return _replay(args)
        if args.command == "figures":
            return _figures(args)
        if args.command == "fit":
            return _fit(args)
    except HessError as err:
        print(_rendered(err.diagnostics, sources), file=sys.stderr)
        return EXIT_USER
    except BrokenPipeError:  # `hess run … | head`: the reader left, nothing is wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print("interrupted; no output files were written", file=sys.stderr)
        _forget_interrupt()
        return EXIT_INTERRUPTED
    except Exception as err:  # noqa: BLE001 - the one place internal errors are turned into an exit code
        if getattr(args, "debug", False):
            traceback.print_exc()
        print(f"hess: internal error: {type(err).__name__}: {err}. This is a bug; rerun with "
              f"--debug for the traceback and report it.", file=sys.stderr)
        return EXIT_INTERNAL
    return 0


def _forget_interrupt() -> None:
    """Exit with 130 although Ctrl-C came while code was executed from a string.

    CPython marks an interrupt as unhandled when it leaves code run by ``exec`` of a string
    (dataclasses, namedtuple and numba define functions that way), even if it is caught further
    out; at exit the process then kills itself with SIGINT (exit -2) instead of returning our
    code. Executing a string that ends normally clears that mark."""
    exec("pass")  # noqa: S102 - a constant string, run for its side effect above


def _rendered(diagnostics, sources: SourceCache) -> str:
    """Diagnostics for stderr: the source lines highlighted on a colour terminal."""
    highlight = None
    if sys.stderr.isatty() and not os.environ.get("NO_COLOR") and \
            os.environ.get("TERM") != "dumb":
        from hessdsl.lang.highlight import terminal_highlighter  # Pygments: colour only

        highlight = terminal_highlighter()
    return render_all(diagnostics, sources, highlight)


def _check(args, sources: SourceCache) -> int:
    # each command loads only its own rooms: numpy and numba stay out of fmt, lsp, --version
    from hessdsl.compile.check import check_file

    failed = False
    for path in args.files:
        checked, problems, lib = check_file(path, args.lib, compile=args.compile)
        sources.texts.update(lib.texts)
        for c in checked:
            print(f"{path}: {c.kind} {c.name}: {c.text}")
        if problems:
            failed = True
            print(_rendered(problems, sources), file=sys.stderr)
    return EXIT_USER if failed else 0


def _fmt(args, sources: SourceCache) -> int:
    """Every file is formatted; files with syntax errors are reported and left alone."""
    # the formatter runs on every save in an editor: it loads the parser, not the solver
    from hessdsl.lang.format import format_text
    from hessdsl.lang.source import read_source
    from hessdsl.results.export import write_atomic

    failed = False
    for path in args.files:
        try:
            text = sys.stdin.read() if path == "-" else read_source(path)
            formatted = format_text(text, "<stdin>" if path == "-" else path)
        except HessError as err:
            failed = True
            print(_rendered(err.diagnostics, sources), file=sys.stderr)
            continue
        if path == "-" and not args.check:
            sys.stdout.write(formatted)
            continue
        if formatted == text:
            continue
        if args.check:
            failed = True
            print(f"{path}: not in the canonical layout; run hess fmt {path}", file=sys.stderr)
        else:
            write_atomic(path, formatted)
            print(f"reformatted {path}")
    return EXIT_USER if failed else 0


class _ProgressBar:
    """A progress bar on stderr, shown only on a terminal and once a run exceeds a second."""

    def __init__(self):
        self.start = time.perf_counter()
        self.shown = False
        self.enabled = sys.stderr.isatty()

    def __call__(self, p) -> None:
        if not self.enabled or (not self.shown and p.elapsed_s < 1.0):
            return
        self.shown = True
        width = 30
        filled = int(width * p.done / max(p.total, 1))
        eta = p.elapsed_s / p.done * (p.total - p.done) if p.done else float("nan")
        sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {p.done}/{p.total} "
                         f"design points, ETA {eta:4.0f} s ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.shown:
            sys.stderr.write("\n")


def _run(args) -> int:
    # the solver and the writers (numba, numpy) load only for the commands that solve
    from hessdsl.results import export
    from hessdsl.solve.study import load
    from hessdsl.views.tables import pair_table, point_table

    if args.rrd_designs is not None and not args.rrd:
        raise HessError(Diagnostic(Span("--rrd-designs"), "--rrd-designs needs --rrd FILE"))
    if args.method == "dp" and args.minimiser != "auto":
        raise HessError(Diagnostic(Span("--minimiser"), "--minimiser numeric chooses PMP's "
                                   "per-step minimiser: --method dp has none",
                                   ("leave out --minimiser numeric",)))
    executor = _executor(args)
    study = load(args.study, args.lib, args.objective, args.gamma, args.study_name)
    study.minimiser = args.minimiser
    bar = _ProgressBar()
    try:
        if executor is not None:
            with executor:
                results = study.run(keep_traces=_keep_traces(args), on_progress=bar,
                                    executor=executor)
        else:
            results = study.run(keep_traces=_keep_traces(args), on_progress=bar,
                                method=args.method)
    finally:
        bar.close()
    if args.rrd:
        from hessdsl.views.rerun_log import select_designs  # rerun: only with --rrd

        try:  # before any output is written: a γ the sweep does not have stops here
            recorded = select_designs(results, args.rrd_designs or "all")
        except ValueError as err:
            raise HessError(Diagnostic(Span("--rrd-designs"), str(err))) from None
    if not args.quiet:
        print(pair_table(results))
        if args.all:
            print(point_table(results))
    if args.json:
        export.write_atomic(args.json, export.json_text(results, __version__))
    if args.csv:
        export.write_atomic(args.csv, export.csv_text(results))
    if args.traces:
        export.write_traces(results, args.traces)
    if args.parquet or args.traces_parquet:
        from hessdsl.results import frames  # pyarrow (60 ms to import): only for Parquet

        if args.parquet:
            frames.write_parquet(results, args.parquet)
        if args.traces_parquet:
            frames.write_traces_parquet(results, args.traces_parquet)
    if args.rrd:
        from hessdsl.views.rerun_log import write_recording  # rerun: only with --rrd

        write_recording(results, args.rrd, recorded)
    return 0


def _keep_traces(args) -> bool:
    return bool(args.traces or args.traces_parquet or args.rrd)


def _executor(args):
    """None (in process), or a Dask executor, not started yet (dask is an optional extra)."""
    name = args.executor or ("dask" if args.scheduler else "local")
    if name == "local":
        if args.scheduler:
            raise HessError(Diagnostic(Span("--scheduler"), "--scheduler needs --executor dask"))
        return None
    for given, name in ((args.method == "dp", "--method dp"),
                        (args.minimiser != "auto", "--minimiser numeric")):
        if given:
            raise HessError(Diagnostic(Span("--executor"), f"{name} runs in process only",
                                       ("leave out --executor dask",)))
    from hessdsl.solve.executors import DaskExecutor, _distributed  # dask: optional extra

    _distributed()  # a clear message now if dask is missing, before compiling
    return DaskExecutor(args.scheduler)


def _tui(args) -> int:
    from hessdsl.views.tui import run_tui  # textual: only the TUI loads it

    return run_tui(args.study, gamma=args.gamma, objective=args.objective, lib_paths=args.lib,
                   out_dir=args.out, study_name=args.study_name)


def _replay(args) -> int:
    from hessdsl.views.rerun_log import replay  # rerun: only recordings load it

    return replay(args.recording)


def _figures(args) -> int:
    # matplotlib and the solver: only this command loads them
    from hessdsl.solve.study import load
    from hessdsl.views.figures import write_figures

    study = load(args.study, args.lib, args.objective, args.gamma, args.study_name)
    results = study.run()
    lossless = study.lossless().run(objective=results.objective)  # Fig. 5's ideal converter
    written = write_figures(results, args.out, lossless)
    for files in written.files.values():
        print("\n".join(str(f) for f in files))
    return 0


def _fit(args) -> int:
    from hessdsl.fit import fit_cell, report  # SymPy and SciPy: only for this command

    print(report(fit_cell(**fit_options(args))))
    return 0


def fit_options(args) -> dict:
    """The keyword arguments of fit_cell from the parsed `hess fit` options."""
    settings = []
    for item in args.set:
        pname, eq, text = item.partition("=")
        if not eq or not pname.strip():
            raise HessError(Diagnostic(Span("--set"), f"cannot read '--set {item}'",
                                       ("write --set NAME=VALUE, e.g. --set 'Q=5 [A*h]'",)))
        settings.append((pname.strip(), text, f"--set {pname.strip()}"))
    tables = []
    for item in args.table:
        pname, eq, path = item.partition("=")
        if not eq or not pname.strip() or not path.strip():
            raise HessError(Diagnostic(Span("--table"), f"cannot read '--table {item}'",
                                       ("write --table VALUES=POINTS.csv, e.g. --table "
                                        "ocv=ocv.csv",)))
        tables.append((pname.strip(), path.strip(), f"--table {pname.strip()}"))
    return dict(data=args.data, name=args.name, base=args.base, fit=args.fit, like=args.like,
                settings=settings, out=args.out, lib_paths=args.lib,
                description=args.description, plot=args.plot, check=args.check, tables=tables)


def program(argv: list[str] | None = None) -> None:
    """`hess …` as a program (the installed command and `python -m hessdsl.cli`): main's exit
    code, without the collector's passes over every object at interpreter exit. Where numba
    was loaded (a first run, a kernel without a native library) they walk what it built:
    0.2-0.3 s (of a 2 s run, before the native libraries). Objects are still freed
    by their reference counts (hess has closed its files by then); only cyclic garbage is left
    to the operating system. (Tests call main() in-process instead.)"""
    code = main(argv)
    gc.freeze()
    sys.exit(code)


if __name__ == "__main__":
    program()
