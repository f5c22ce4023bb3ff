"""The `hess` command: argument parsing and rendering only; all work goes through the API.

Exit codes: 0 success, 1 user error (rendered diagnostics), 2 bad command line,
70 internal error (a bug: rerun with --debug for the traceback), 130 interrupted.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import traceback

from hessdsl import __version__
from hessdsl.diagnostics import HessError, SourceCache, render_all

EXIT_USER, EXIT_INTERNAL, EXIT_INTERRUPTED = 1, 70, 130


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
    common(c)

    r = sub.add_parser("run", help="run a study: γ sweep × cell pairs, PMP power split")
    r.add_argument("study")
    r.add_argument("--objective", choices=("energy", "tco", "energy_cs"))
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
    r.add_argument("--quiet", action="store_true", help="no tables on stdout")
    r.add_argument("--rrd", metavar="FILE", help="write a Rerun recording (every design's "
                                                 "time traces, the sweep summary)")
    common(r)

    t = sub.add_parser("tui", help="interactive terminal view: live sweep, traces, outputs")
    t.add_argument("study", nargs="?", help="study file (default: pick one)")
    t.add_argument("--objective", choices=("energy", "tco", "energy_cs"))
    t.add_argument("--gamma", type=_parse_range, metavar="A:STEP:B")
    which_study(t)
    t.add_argument("--out", default=".", metavar="DIR", help="folder for JSON, .rrd, figures")
    common(t)

    rp = sub.add_parser("replay", help="open a .rrd recording in the Rerun viewer")
    rp.add_argument("recording")

    f = sub.add_parser("figures", help="write the paper's figures (PNG and SVG)")
    f.add_argument("study")
    f.add_argument("--out", default="figures", metavar="DIR")
    f.add_argument("--objective", choices=("energy", "tco", "energy_cs"))
    f.add_argument("--gamma", type=_parse_range, metavar="A:STEP:B")
    which_study(f)
    common(f)

    from hessdsl.solve import fit  # `hess fit`: its options live with the fit (docs/fit.md)

    fit.add_parser(sub, common)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    sources = SourceCache()
    try:
        if args.command == "check":
            return _check(args, sources)
        if args.command == "run":
            return _run(args)
        if args.command == "tui":
            return _tui(args)
        if args.command == "replay":
            return _replay(args)
        if args.command == "figures":
            return _figures(args)
        if args.command == "fit":
            from hessdsl.solve.fit import run as fit_run

            return fit_run(args)
    except HessError as err:
        print(render_all(err.diagnostics, sources), file=sys.stderr)
        return EXIT_USER
    except BrokenPipeError:  # `hess run … | head`: the reader left, nothing is wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print("interrupted; no output files were written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as err:  # noqa: BLE001 - the one place internal errors are turned into an exit code
        if getattr(args, "debug", False):
            traceback.print_exc()
        print(f"hess: internal error: {type(err).__name__}: {err}. This is a bug; rerun with "
              f"--debug for the traceback and report it.", file=sys.stderr)
        return EXIT_INTERNAL
    return 0


def _check(args, sources: SourceCache) -> int:
    from hessdsl.compile.check import check_file

    failed = False
    for path in args.files:
        checked, problems, lib = check_file(path, args.lib)
        sources.texts.update(lib.texts)
        for c in checked:
            print(f"{path}: {c.kind} {c.name}: {c.text}")
        if problems:
            failed = True
            print(render_all(problems, sources), file=sys.stderr)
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
    from hessdsl.results import export
    from hessdsl.solve.study import load
    from hessdsl.views.tables import pair_table, point_table

    executor = _executor(args)
    study = load(args.study, args.lib, args.objective, args.gamma, args.study_name)
    study.minimiser = args.minimiser
    bar = _ProgressBar()
    try:
        if args.method == "dp":
            from hessdsl.solve.dp import solve_dp

            results = solve_dp(study, None, study.objective,
                               keep_traces=bool(args.traces or args.rrd), on_progress=bar)
        elif executor is not None:
            with executor:
                results = study.run(keep_traces=bool(args.traces or args.rrd),
                                    on_progress=bar, executor=executor)
        else:
            results = study.run(keep_traces=bool(args.traces or args.rrd), on_progress=bar)
    finally:
        bar.close()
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
    if args.rrd:
        from hessdsl.views.rerun_log import write_recording

        write_recording(results, args.rrd)
    return 0


def _executor(args):
    """None (in process), or a Dask executor, not started yet (dask is an optional extra)."""
    from hessdsl.diagnostics import Diagnostic, Span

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
    from hessdsl.solve.executors import DaskExecutor, _distributed

    _distributed()  # a clear message now if dask is missing, before compiling
    return DaskExecutor(args.scheduler)


def _tui(args) -> int:
    from hessdsl.views.tui import run_tui

    return run_tui(args.study, gamma=args.gamma, objective=args.objective, lib_paths=args.lib,
                   out_dir=args.out, study_name=args.study_name)


def _replay(args) -> int:
    from hessdsl.views.rerun_log import replay

    return replay(args.recording)


def _figures(args) -> int:
    from hessdsl.solve.study import load
    from hessdsl.views.figures import study_figures

    study = load(args.study, args.lib, args.objective, args.gamma, args.study_name)
    written, _, _ = study_figures(study, args.out, lib_paths=args.lib)
    for files in written.files.values():
        print("\n".join(str(f) for f in files))
    return 0


if __name__ == "__main__":
    sys.exit(main())
