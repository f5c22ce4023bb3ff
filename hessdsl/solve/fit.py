"""`hess fit`: open-circuit-voltage parameters of a cell from datasheet discharge-curve points.

The voltage law is not written here: it is the cell class of the library (default
``HESS.Cells.GenericCell``, paper-study §4), elaborated, causalized with the discharged
charge ``It``, the temperature ``T`` and the current ``I`` known, and solved with SymPy for
``Voc`` (or, with a current column, the terminal voltage ``V = Voc - R*I``) as an expression
of the parameters. That expression and its derivatives with respect to the fitted
parameters (``sympy.diff``) are turned into one numpy function by the project's code
generator. So a cell class with another OCV law can be fitted with ``--base`` as long as it
has the parameters ``V0, K, A, m, B``.

Two modes:

* ``fit3``: ``V0, K, A`` with ``m`` and ``B`` given. The law is linear in these three (this
  is checked on the expression), so one linear least-squares solve gives the exact optimum.
* ``fit5``: ``V0, K, A, m, B`` by bounded nonlinear least squares
  (``scipy.optimize.least_squares``, analytic Jacobian) with ``m > max(It/Q(T))`` (the
  polarisation term stays finite at every point) and ``B >= 0``, started from the best
  three-parameter fit over a scan of ``B``.

The result is written as a ``.hess`` model ``NAME extends GenericCell(...)`` built as a syntax
tree, printed with :func:`hessdsl.lang.printer.unparse` in the layout of `hess fmt`, then
elaborated again before it is written. Data files are read strictly; every problem is a located
:class:`~hessdsl.diagnostics.HessError`. See ``docs/fit.md``.
"""

from __future__ import annotations

import csv
import math
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hessdsl.diagnostics import Collector, Diagnostic, HessError, Span, did_you_mean, error

DEFAULT_BASE = "HESS.Cells.GenericCell"
LINEAR = ("V0", "K", "A")
ALL = ("V0", "K", "A", "m", "B")
DIGITS = 8
"""Significant digits of the fitted values written to the .hess file."""

MAX_ROWS = 100_000
_KNOWN = ("It", "T", "I")  # the cell's state of charge, temperature and current

# ---- the datasheet CSV -------------------------------------------------------------------

# role: (header names accepted, case-insensitive; default unit; what it is)
COLUMNS = {
    "capacity": (("capacity", "it"), "A*h", "discharged capacity since full"),
    "soc": (("soc",), "1", "state of charge, 1 = full"),
    "voltage": (("voltage", "v"), "V", "terminal voltage"),
    "current": (("current", "i"), "A", "discharge current"),
    "temperature": (("temperature", "t"), "K", "cell temperature"),
}
_HEADER = re.compile(r"^\s*([^\[\]]*?)\s*(?:\[\s*([^\]]*?)\s*\])?\s*$")


@dataclass(frozen=True)
class Column:
    role: str
    index: int  # 0-based cell index in the row
    header: str  # as written
    unit: str  # as written, or the default


@dataclass(frozen=True, eq=False)
class Points:
    """Datasheet points, in SI. ``lines`` are the 1-based file lines of the points."""

    path: str
    lines: np.ndarray
    voltage: np.ndarray  # V
    capacity: np.ndarray | None  # C, discharged since full
    soc: np.ndarray | None  # fraction
    current: np.ndarray | None  # A, discharge positive
    temperature: np.ndarray | None  # K
    columns: dict[str, Column]

    def __len__(self) -> int:
        return int(self.lines.size)


def _field_columns(line: str) -> list[tuple[int, int]]:
    """(start, end) 1-based character columns of each CSV field of a line (for carets)."""
    out, start, quoted = [], 0, False
    for i, ch in enumerate(line):
        if ch == '"':
            quoted = not quoted
        elif ch == "," and not quoted:
            out.append((start + 1, i + 1))
            start = i + 1
    out.append((start + 1, len(line) + 1))
    return out


def _lines(path: str) -> Iterator[tuple[int, str]]:
    try:
        fh = open(path, "rb")  # noqa: SIM115 - opened apart from `with` to word its errors
    except FileNotFoundError:
        raise error(Span(path), "datasheet file not found") from None
    except IsADirectoryError:
        raise error(Span(path), "datasheet path is a directory, not a CSV file") from None
    except OSError as exc:
        raise error(Span(path), f"cannot read datasheet file: {exc.strerror or exc}") from None
    with fh:
        for lineno, raw in enumerate(fh, start=1):
            if lineno == 1 and raw[:2] in (b"\xff\xfe", b"\xfe\xff"):
                raise error(Span(path, 1, 1), "the file is UTF-16 encoded; datasheet files "
                                              "must be UTF-8", 'save it as "CSV UTF-8"')
            try:
                text = raw.decode("utf-8-sig" if lineno == 1 else "utf-8")
            except UnicodeDecodeError as exc:
                col = len(raw[: exc.start].decode("utf-8", errors="replace")) + 1
                raise error(Span(path, lineno, col),
                            f"not valid UTF-8: byte 0x{raw[exc.start]:02x}",
                            'save the file as UTF-8 ("CSV UTF-8" in spreadsheet programs)'
                            ) from None
            yield lineno, text.rstrip("\r\n")


def read_points(path: str | os.PathLike[str]) -> Points:
    """Read datasheet discharge-curve points from a CSV file with a header row.

    Columns (header names are case-insensitive; a unit may follow in brackets, e.g.
    ``capacity [mA*h]``, ``temperature [degC]``, ``soc [%]``):

    * ``capacity`` (or ``It``): discharged capacity since full, default A*h, or ``soc``:
      state of charge (fraction, default unit 1) — exactly one of the two;
    * ``voltage`` (or ``V``): terminal voltage, default V (required);
    * ``current`` (or ``I``): discharge current, default A (optional: the voltage is then
      the terminal voltage under that current, corrected with the cell's resistance);
    * ``temperature`` (or ``T``): default K (optional; else the fit is at ``Tref``).

    Other columns are ignored. Lines starting with ``#`` and blank lines are skipped.
    """
    from hessdsl.model import units

    spath = os.fspath(path)
    rows = ((n, t) for n, t in _lines(spath) if t.strip() and not t.lstrip().startswith("#"))
    first = next(rows, None)
    if first is None:
        raise error(Span(spath), "datasheet file is empty",
                    "expected a header row such as 'capacity,voltage' and one row per point")
    header_line, header_text = first
    try:
        header = next(csv.reader([header_text], strict=True))
    except csv.Error as exc:
        raise error(Span(spath, header_line, 1), f"malformed CSV: {exc}") from None
    spans = _field_columns(header_text)

    def cell_span(line: int, i: int, positions) -> Span:
        a, b = positions[i] if i < len(positions) else (1, 1)
        return Span(spath, line, a, line, max(b, a + 1))

    def is_number(text: str) -> bool:
        try:
            float(text)
        except ValueError:
            return False
        return True

    if all(is_number(c.strip()) for c in header):
        raise error(Span(spath, header_line, 1),
                    "no header row: the first line holds numbers, not column names",
                    "add a first line naming the columns, e.g. 'capacity,voltage' "
                    "(capacity in A*h, voltage in V)")
    found: dict[str, Column] = {}
    problems: list[Diagnostic] = []
    infos = {}
    names = []
    for i, cell in enumerate(header):
        m = _HEADER.match(cell)
        name = (m.group(1) if m else cell).strip()
        names.append(name)
        role = next((r for r, (aliases, _, _) in COLUMNS.items() if name.lower() in aliases),
                    None)
        if role is None:
            continue
        span = cell_span(header_line, i, spans)
        if role in found:
            problems.append(Diagnostic(span, f"column '{name}' ({COLUMNS[role][2]}) appears "
                                             "twice in the header"))
            continue
        unit_text = (m.group(2) if m and m.group(2) is not None else COLUMNS[role][1]) or "1"
        try:
            info = units.unit(unit_text, span) if unit_text != "1" else units.unit("", span)
        except HessError as err:
            problems.extend(err.diagnostics)
            continue
        expected = units.unit(COLUMNS[role][1] if COLUMNS[role][1] != "1" else "", span).dims
        if info.dims != expected:
            problems.append(Diagnostic(
                span, f"column '{name}' ({COLUMNS[role][2]}) is in {unit_text}, but it needs "
                      f"a unit of {units.describe(expected)}",
                (f"write e.g. {name} [{COLUMNS[role][1]}]",)))
            continue
        found[role] = Column(role, i, cell.strip(), unit_text)
        infos[role] = info
    if problems:
        raise HessError(problems)
    header_span = Span(spath, header_line, 1)
    shown = "columns found: " + ", ".join(f"'{h.strip()}'" for h in header)
    if "capacity" in found and "soc" in found:
        raise error(cell_span(header_line, found["soc"].index, spans),
                    "give either a capacity or a soc column, not both")
    unknown = [h for h in names if not any(h.lower() in a for a, _, _ in COLUMNS.values())]

    def misspelt(*roles) -> str:
        aliases = [a for r in roles for a in COLUMNS[r][0]]
        for h in unknown:
            hint = did_you_mean(h.lower(), aliases)
            if hint:
                return f"'{h}' is not a column name hess fit knows: {hint}"
        return ""

    missing = []
    if "capacity" not in found and "soc" not in found:
        missing.append(Diagnostic(header_span, "no 'capacity' (discharged A*h) or 'soc' column "
                                               "in the header",
                                  (shown, misspelt("capacity", "soc"))))
    if "voltage" not in found:
        missing.append(Diagnostic(header_span, "no 'voltage' column in the header",
                                  (shown, misspelt("voltage"))))
    if missing:
        if len(header) == 1 and (";" in header_text or "\t" in header_text):
            missing[0] = Diagnostic(missing[0].span, missing[0].message,
                                    (*missing[0].hints, "the file seems to separate cells with "
                                     "';' or tabs; only ',' is supported"))
        raise HessError(missing)

    width = len(header)
    lines: list[int] = []
    values: dict[str, list[float]] = {r: [] for r in found}
    ragged, bad = Collector("ragged rows"), Collector("bad cells")
    for line, text in rows:
        if len(lines) >= MAX_ROWS:
            raise error(Span(spath, line, 1), f"more than {MAX_ROWS} data rows; a datasheet "
                                              "curve needs a few dozen points")
        try:
            row = next(csv.reader([text], strict=True))
        except csv.Error as exc:
            raise error(Span(spath, line, 1), f"malformed CSV: {exc}") from None
        lines.append(line)
        if len(row) != width:
            ragged.add(Span(spath, line, 1),
                       f"ragged row: {len(row)} cells, but the header has {width} columns")
            continue
        positions = _field_columns(text)
        for role, col in found.items():
            cell = row[col.index].strip()
            try:
                x = float(cell)
                if not math.isfinite(x):
                    raise ValueError
            except ValueError:
                x = math.nan
                what = "empty cell" if not cell else f"not a finite number: '{cell}'"
                bad.add(cell_span(line, col.index, positions),
                        f"{what} in column '{col.header}'")
            values[role].append(x)
    if ragged.count or bad.count:
        raise HessError(ragged.diagnostics() + bad.diagnostics())
    if not lines:
        raise error(Span(spath, header_line, 1), "no data rows after the header")

    line_no = np.asarray(lines, dtype=np.int64)
    si = {r: np.asarray(v) * infos[r].factor + infos[r].offset for r, v in values.items()}

    def check(role, bad_mask, message, *hints):
        if role not in si:
            return
        c = Collector(f"rows with {message.split(' ')[0]} values")
        for k in np.flatnonzero(bad_mask(si[role])):
            raw = values[role][k]
            c.add(Span(spath, int(line_no[k]), 1),
                  f"{message} in column '{found[role].header}': {raw:g}", *hints)
        return c.diagnostics()

    problems = []
    problems += check("capacity", lambda x: x < 0, "negative discharged capacity",
                      "capacity is the charge taken out since full: 0 at full charge") or []
    problems += check("soc", lambda x: x > 1, "state of charge above 1",
                      "soc is a fraction (1 = full); write 'soc [%]' for percent") or []
    problems += check("voltage", lambda x: x <= 0, "voltage <= 0") or []
    problems += check("temperature", lambda x: x <= 0, "temperature <= 0 K",
                      "write 'temperature [degC]' for Celsius") or []
    if problems:
        raise HessError(problems)
    return Points(spath, line_no, si["voltage"], si.get("capacity"), si.get("soc"),
                  si.get("current"), si.get("temperature"), found)


# ---- the cell voltage, compiled from the .hess model -------------------------------------


@dataclass
class CellVoltage:
    """``target`` (``Voc``, or ``V`` with the IR drop) of a cell class as a numpy function of
    ``It``, ``T``, ``I`` and the parameters, with its derivatives in the ``fitted``
    parameters. Everything is SI (``It`` in C, ``B`` in 1/C)."""

    base: str
    target: str
    fitted: tuple[str, ...]
    args: tuple[str, ...]
    expression: object  # sympy expression of the target
    derivatives: tuple  # sympy d(target)/d(p) for p in fitted
    source: str  # generated Python
    _fn: object = field(repr=False, default=None)

    @property
    def parameters(self) -> set[str]:
        """Parameters the target depends on (other than the fitted ones)."""
        return set(self.args) - set(_KNOWN) - set(self.fitted)

    def linear_in(self, names) -> bool:
        """True when the target is linear in ``names`` (every derivative free of them)."""
        for n in names:
            used = {str(s) for s in self.derivatives[self.fitted.index(n)].free_symbols}
            if used & set(names):
                return False
        return True

    def __call__(self, env: dict):
        """(target, capacity Q(T), Jacobian n×len(fitted)) at ``env`` (arrays broadcast)."""
        out = self._fn(*[env[a] for a in self.args])
        shape = np.broadcast_shapes(*(np.shape(env[a]) for a in _KNOWN))
        value = np.broadcast_to(np.asarray(out[0], dtype=float), shape)
        capacity = np.broadcast_to(np.asarray(out[1], dtype=float), shape)
        jac = np.stack([np.broadcast_to(np.asarray(d, dtype=float), shape) for d in out[2:]],
                       axis=-1)
        return value, capacity, jac


def compile_voltage(flat, target: str = "Voc", fitted=ALL) -> CellVoltage:
    """Causalize the cell's equations (It, T, I known), solve for ``target`` with SymPy,
    differentiate it in ``fitted`` and generate one numpy function."""
    import sympy as sp

    from hessdsl.compile.codegen import generate_function, load_functions
    from hessdsl.compile.solve import causalize, inline, prune
    from hessdsl.compile.symbolic import symbol, to_sympy
    from hessdsl.compile.system import build_system
    from hessdsl.model.evaluate import evaluate_parameters

    where = flat.span or Span(flat.name)
    variables = flat.variables
    hint = f"the base class must be a cell like {DEFAULT_BASE}"
    for name, kind in (("It", "state"), ("T", "state"), ("I", "input")):
        v = variables.get(name)
        ok = v is not None and (v.is_state if kind == "state" else v.variability == "input")
        if not ok:
            raise error(where, f"'{flat.name}' has no {kind} '{name}', so it is not a cell "
                               "model hess fit can use", hint)
    if target not in variables or variables[target].is_parameter:
        raise error(where, f"'{flat.name}' has no variable '{target}'", hint)
    for p in fitted:
        if p not in variables or not variables[p].is_parameter:
            raise error(where, f"'{flat.name}' has no parameter '{p}' to fit", hint)

    system = build_system(flat)
    residuals = [to_sympy(e.lhs) - to_sympy(e.rhs) for e in system.equations]
    with np.errstate(all="ignore"):
        env = {k: v for k, v in evaluate_parameters(flat, {}, 1).items()
               if not isinstance(v, str)}
    assignments = causalize(residuals, [e.span for e in system.equations],
                            list(system.unknowns), env, {}, system.name)
    solved = {n for n, _ in assignments}
    outputs = [target] + (["Qt"] if "Qt" in solved else [])
    needed = prune(assignments, outputs)
    expr = inline(symbol(target), needed, set())
    capacity = inline(symbol("Qt"), needed, set()) if "Qt" in solved else symbol("Q")
    derivatives = tuple(sp.diff(expr, symbol(p)) for p in fitted)
    free = set().union(*(e.free_symbols for e in (expr, capacity, *derivatives)))
    names = {str(s) for s in free}
    stray = names - set(_KNOWN) - {v.name for v in flat.parameters()}
    if stray:
        raise error(where, f"'{target}' of '{flat.name}' depends on {', '.join(sorted(stray))}"
                           ", not only on It, T, I and parameters", hint)
    args = tuple(_KNOWN) + tuple(sorted(names - set(_KNOWN)))
    assigns = [("out.value", expr), ("out.Q", capacity)]
    assigns += [(f"out.d_{p}", d) for p, d in zip(fitted, derivatives, strict=True)]
    source = generate_function("cell_voltage", list(args), assigns, [n for n, _ in assigns])
    fn = load_functions(source)["cell_voltage"]
    return CellVoltage(flat.name, target, tuple(fitted), args, expr, derivatives, source, fn)


# ---- least squares -----------------------------------------------------------------------


@dataclass
class FitResult:
    """Fitted values (SI) and the residuals ``model - data`` (V) at the points."""

    mode: int  # 3 or 5
    values: dict[str, float]
    stderr: dict[str, float]  # one standard error each (nan with as many points as unknowns)
    residuals: np.ndarray
    lines: np.ndarray
    at_bound: tuple[str, ...] = ()
    evaluations: int = 1

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals**2)))

    @property
    def max_error(self) -> float:
        return float(np.max(np.abs(self.residuals)))

    @property
    def max_line(self) -> int:
        return int(self.lines[int(np.argmax(np.abs(self.residuals)))])


def _stderr(jac: np.ndarray, residuals: np.ndarray, names) -> dict[str, float]:
    n, k = jac.shape
    if n <= k:
        return {p: math.nan for p in names}
    s2 = float(residuals @ residuals) / (n - k)
    cov = np.linalg.pinv(jac.T @ jac) * s2
    return {p: float(np.sqrt(max(cov[i, i], 0.0))) for i, p in enumerate(names)}


def _linear(model: CellVoltage, env: dict, data: np.ndarray, span: Span):
    """Exact least squares in V0, K, A (the others fixed in ``env``): (x, sse, jac)."""
    idx = [model.fitted.index(p) for p in LINEAR]
    trial = dict(env, **{p: 0.0 for p in LINEAR})
    offset, _, jac = model(trial)
    cols = jac[:, idx]
    scale = np.linalg.norm(cols, axis=0)
    scale[scale == 0] = 1.0
    x, _, rank, _ = np.linalg.lstsq(cols / scale, data - offset, rcond=None)
    if rank < len(LINEAR) and span is not None:
        raise error(span, f"the points do not determine V0, K and A (rank {rank} of 3)",
                    "give points over the whole discharge curve, from full to empty")
    x = x / scale
    r = offset + cols @ x - data
    return x, float(r @ r), cols


def fit_points(model: CellVoltage, known: dict, data: np.ndarray, lines: np.ndarray,
               mode: int = 3, span: Span | None = None) -> FitResult:
    """Fit ``model`` to ``data`` (V) at the points in ``known`` (It, T, I arrays and every
    parameter, SI). ``mode`` 3 keeps m and B at their values in ``known``; mode 5 fits them
    too, starting from the best three-parameter fit over a scan of B around ``known['B']``
    (or 10/Q when it is not finite)."""
    span = span or Span("<data>")
    n = data.size
    k = 3 if mode == 3 else 5
    if n < k:
        raise error(span, f"a {k}-parameter fit needs at least {k} points, found {n}")
    if mode == 3:
        if not model.linear_in(LINEAR):
            raise error(span, f"the voltage of '{model.base}' is not linear in V0, K, A",
                        "use --fit5")
        x, _, cols = _linear(model, known, data, span)
        values = dict(zip(LINEAR, map(float, x), strict=True))
        value, _, _ = model(dict(known, **values))
        r = value - data
        return FitResult(3, values, _stderr(cols, r, LINEAR), r, lines)

    from scipy.optimize import least_squares

    if not model.linear_in(LINEAR):
        raise error(span, f"the voltage of '{model.base}' is not linear in V0, K, A, so the "
                          "five-parameter fit has no start", "set V0, K, A in the base class")
    _, capacity, _ = model(dict(known, **{p: 0.0 for p in LINEAR}))
    m_low = float(np.max(known["It"] / capacity)) * (1 + 1e-9)
    m0 = float(known.get("m", math.nan))
    if not math.isfinite(m0) or m0 <= m_low:
        m0 = max(1.05, m_low * 1.02)
    Q = float(np.min(capacity))
    B_given = float(known.get("B", math.nan))
    candidates = list(10.0 / Q * np.logspace(-1.5, 1.5, 31))
    if math.isfinite(B_given) and B_given > 0:
        candidates.append(B_given)
    best = None
    for B in candidates:
        x, sse, _ = _linear(model, dict(known, m=m0, B=B), data, None)
        if np.isfinite(sse) and (best is None or sse < best[0]):
            best = (sse, x, B)
    if best is None:
        raise error(span, "no start for the five-parameter fit: the voltage is not finite")
    x0 = np.array([*best[1], m0, best[2]])

    def unpack(x):
        return dict(known, V0=x[0], K=x[1], A=x[2], m=x[3], B=x[4])

    order = [model.fitted.index(p) for p in ALL]

    def residual(x):
        value, _, _ = model(unpack(x))
        return value - data

    def jacobian(x):
        _, _, jac = model(unpack(x))
        return jac[:, order]

    lo = np.array([-np.inf, -np.inf, -np.inf, m_low, 0.0])
    sol = least_squares(residual, x0, jac=jacobian, bounds=(lo, np.full(5, np.inf)),
                        method="trf", x_scale="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15,
                        max_nfev=5000)
    x = sol.x
    values = dict(zip(ALL, map(float, x), strict=True))
    r = residual(x)
    at_bound = tuple(p for p, lb, v in zip(ALL, lo, x, strict=True)
                     if np.isfinite(lb) and v <= lb * (1 + 1e-6) + 1e-300)
    return FitResult(5, values, _stderr(jacobian(x), r, ALL), r, lines, at_bound, sol.nfev)


# ---- the generated cell model ------------------------------------------------------------


_NUMBER = re.compile(r"^\s*([+-]?)\s*((?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*"
                     r"(?:\[\s*([^\]]*?)\s*\])?\s*$")
_IDENT = re.compile(r"^[A-Za-z_][A-Za-z_0-9]*$")


def _number(value: float, unit: str | None, digits: int = DIGITS):
    """An AST literal for ``value`` (in ``unit``), negative as unary minus."""
    from hessdsl.lang import ast

    text = f"{abs(value):.{digits}g}"
    num = ast.Num(float(text), text, unit or None)
    return ast.Unary("-", num) if value < 0 else num


def _si_to_display(value: float, unit: str) -> float:
    from hessdsl.model import units

    if not unit:
        return value
    info = units.unit(unit, Span(unit))
    return (value - info.offset) / info.factor


def _display_to_si(value: float, unit: str) -> float:
    from hessdsl.model import units

    if not unit:
        return value
    info = units.unit(unit, Span(unit))
    return value * info.factor + info.offset


def setting_value(var, text: str, label: str):
    """A command-line value (``2.8571``, ``2.8571 [1/(A*h)]``, ``NCA``) as an AST literal for
    parameter ``var``; a plain number gets the parameter's declared unit."""
    from hessdsl.lang import ast
    from hessdsl.model import units

    span = Span(label)
    if var.base_type == "String":
        t = text.strip()
        if len(t) >= 2 and t[0] == t[-1] == '"':
            t = t[1:-1]
        return ast.Str(t)
    if var.base_type == "Boolean":
        if text.strip() not in ("true", "false"):
            raise error(span, f"'{var.name}' is a Boolean: write true or false")
        return ast.Bool(text.strip() == "true")
    m = _NUMBER.match(text)
    if m is None:
        example = f"{text.strip().split(' ')[0] or '1.5'} [{var.unit}]" if var.unit else "1.5"
        raise error(span, f"cannot read '{text}' as a value of '{var.name}'",
                    f"write a number with an optional unit, e.g. {example}")
    sign, digits, unit_text = m.groups()
    if unit_text is not None:
        info = units.unit(unit_text, span)
        if info.dims != (var.dims or units.DIMENSIONLESS):
            raise error(span, f"'{text}' has unit {units.describe(info.dims)}, but "
                              f"'{var.name}' is in {var.unit or '1'} "
                              f"({units.describe(var.dims or units.DIMENSIONLESS)})",
                        f"write {digits} [{var.unit}]" if var.unit else f"write {digits}")
    else:
        unit_text = var.unit or None
    num = ast.Num(float(digits), digits, unit_text)
    return ast.Unary("-", num) if sign == "-" else num


def package_of(path: str | os.PathLike[str], lib_paths=()) -> tuple[str, ...]:
    """The package a .hess file at ``path`` belongs to: its folder relative to a library root
    (``--lib``, ``HESS_PATH``, the standard library), else the chain of enclosing folders
    holding a ``package.hess``; () when it is in no package."""
    return _package_and_root(path, lib_paths)[0]


def _package_and_root(path, lib_paths=()) -> tuple[tuple[str, ...], Path | None]:
    """(package, the library root it is found from, or None when that root is not one of
    the known roots)."""
    from hessdsl.model.library import library_roots

    folder = Path(path).resolve().parent
    for root in library_roots(None, list(lib_paths)):
        try:
            rel = folder.relative_to(root)
        except ValueError:
            continue
        if all(_IDENT.match(p) for p in rel.parts):
            return tuple(rel.parts), root
    parts: list[str] = []
    while (folder / "package.hess").is_file() and _IDENT.match(folder.name):
        parts.insert(0, folder.name)
        folder = folder.parent
    return tuple(parts), (folder if parts else None)


def _inherited_modifiers(lib, entry, base) -> dict:
    """Modifiers that ``entry`` (a subclass of ``base``) applies to ``base``'s elements, through
    its chain of extends clauses; the outer one wins. Keyed by dotted path."""
    from hessdsl.lang import ast
    from hessdsl.model.library import ClassEntry

    out: dict = {}
    for ext in entry.node.extends:
        b = lib.resolve(entry, ext.base, ext.span, entry.file)
        if not isinstance(b, ClassEntry) or not lib.is_subclass(b, base):
            continue
        inner = {} if b.qname == base.qname else _inherited_modifiers(lib, b, base)
        inner.update({".".join(m.path): m for m in ext.mods
                      if isinstance(m, (ast.Modification, ast.Redeclaration))})
        out.update(inner)
    return out


@dataclass
class CellFit:
    """What `hess fit` did: the points, the fit, the model text and where it went."""

    name: str
    base: str
    like: str | None
    points: Points
    result: FitResult
    model: CellVoltage
    temperature: np.ndarray  # K, per point
    text: str
    path: Path
    within: tuple[str, ...]
    units: dict[str, str]  # display unit of each fitted parameter
    rms: float  # of the written (rounded) values
    max_error: float
    max_line: int
    unset: list[str]  # parameters still without a value
    notes: list[str] = field(default_factory=list)
    written: bool = False

    def display(self, name: str) -> float:
        return _si_to_display(self.result.values[name], self.units[name])


def _class_entry(lib, qname: str, label: str):
    from hessdsl.model.library import ClassEntry

    parts = tuple(qname.split("."))
    if not all(_IDENT.match(p) for p in parts):
        raise error(Span(label), f"'{qname}' is not a class name like {DEFAULT_BASE}")
    entry = lib.resolve(None, parts, Span(label))
    if not isinstance(entry, ClassEntry) or entry.kind not in ("model", "record"):
        raise error(Span(label), f"'{qname}' is not a model class")
    return entry


def _generated_file(path: Path, name: str, description: str, within, base_qname, mods):
    from hessdsl.lang import ast

    base = tuple(base_qname)
    imports: tuple = ()
    if within == base[:-1]:
        ref = base[-1:]
    elif len(base) > 1:
        imports = (ast.Import(base[:-1]),)
        ref = base[-2:]
    else:
        ref = base
    cls = ast.ClassDef("model", name, description,
                       extends=(ast.Extends(ref, tuple(mods)),))
    return ast.File(str(path), tuple(within) or None, imports, (cls,))


def fit_cell(data: str | os.PathLike[str], name: str, *, mode: int = 3,
             base: str = DEFAULT_BASE, like: str | None = None,
             settings: list[tuple[str, str, str]] = (), out: str | os.PathLike | None = None,
             lib_paths=(), description: str | None = None, digits: int = DIGITS,
             write: bool = True) -> CellFit:
    """Fit the OCV parameters of ``base`` to the points of ``data`` and write the cell.

    ``settings`` are (parameter, value text, label for messages) from the command line, e.g.
    ``("B", "2.8571 [1/(A*h)]", "--B")``; they win over the modifiers of the ``like`` cell,
    which win over the base class's defaults. ``out`` defaults to ``NAME.hess``."""
    from hessdsl.diagnostics import source_lines
    from hessdsl.lang import ast
    from hessdsl.lang.format import format_text
    from hessdsl.lang.parser import KEYWORDS
    from hessdsl.lang.printer import unparse
    from hessdsl.model.elaborate import Elaborator
    from hessdsl.model.evaluate import evaluate_parameters
    from hessdsl.model.library import Library, library_roots
    from hessdsl.results.export import write_atomic

    if mode not in (3, 5):
        raise ValueError(f"mode must be 3 or 5, got {mode!r}")

    if not _IDENT.match(name) or name in KEYWORDS:
        raise error(Span("--name"), f"'{name}' is not a valid class name",
                    "a name is letters, digits and '_', not starting with a digit, and not a "
                    "keyword")
    path = Path(out) if out is not None else Path(f"{name}.hess")
    if path.suffix != ".hess":
        raise error(Span("--out"), f"'{path}' does not end in .hess")
    if path.parent != Path("") and not path.parent.is_dir():
        raise error(Span("--out"), f"folder '{path.parent}' does not exist")
    within, root = _package_and_root(path, lib_paths)
    notes = []
    if within and root not in library_roots(None, list(lib_paths)):
        lib_paths = [*lib_paths, root]  # the package's root folder: needed to find it
        notes.append(f"'{'.'.join(within)}' is a package under {root}: check the cell with "
                     f"hess check --lib {root} {path}")
    if within and path.stem != name:
        raise error(Span("--out"), f"'{path}' lies in package '{'.'.join(within)}', where the "
                                   f"file of class '{name}' must be named {name}.hess")
    abspath = path.resolve()
    lib = Library(library_roots(abspath, list(lib_paths)))
    base_entry = _class_entry(lib, base, "--base")
    elab = Elaborator(lib)
    base_flat = elab.flatten(base_entry, check_values=False)
    for p in ALL:
        v = base_flat.variables.get(p)
        if v is None or not v.is_parameter:
            raise error(Span("--base"), f"'{base_entry.name}' has no parameter "
                        f"'{p}' to fit", f"the base class must be a cell like {DEFAULT_BASE}")
    like_entry = None
    mods: dict = {}
    if like is not None:
        like_entry = _class_entry(lib, like, "--like")
        if not lib.is_subclass(like_entry, base_entry):
            raise error(Span("--like"), f"'{like_entry.name}' does not extend "
                                        f"'{base_entry.name}'", "choose a cell of the base class")
        Elaborator(lib).flatten(like_entry, check_values=False)  # its own errors, located
        mods = _inherited_modifiers(lib, like_entry, base_entry)
    fitted = LINEAR if mode == 3 else ALL

    given = {}
    for pname, text, label in settings:
        v = base_flat.variables.get(pname)
        if v is None or not v.is_parameter:
            params = [x.name for x in base_flat.parameters()]
            raise error(Span(label), f"'{base_entry.name}' has no parameter '{pname}'",
                        did_you_mean(pname, params))
        if pname in LINEAR:
            raise error(Span(label), f"'{pname}' is fitted; it cannot be set")
        given[pname] = ast.Modification((pname,), setting_value(v, text, label))
    mods.update(given)
    start = {k: m for k, m in mods.items() if k not in LINEAR}

    points = read_points(data)
    file_span = Span(points.path)

    def elaborate(mod_list, desc):
        f = _generated_file(abspath, name, desc, within, base_entry.qname, mod_list)
        text = format_text(unparse(f), str(abspath))  # the layout `hess fmt` keeps
        lib2 = Library(library_roots(abspath, list(lib_paths)))
        try:
            tree = lib2.add_text(text, str(abspath))
            entry = lib2.entries_of_file(tree)[0]
            flat = Elaborator(lib2).flatten(entry, check_values=False)
        except HessError as err:
            lines = source_lines(text)
            raise HessError([Diagnostic(
                d.span, d.message, (*d.hints, "in the generated model, which was not written"),
                source_line=lines[d.span.line - 1] if d.span.path == str(abspath)
                and 0 < d.span.line <= len(lines) else None) for d in err.diagnostics]) from None
        with np.errstate(all="ignore"):
            env = evaluate_parameters(flat, {}, 1)
        values = {k: (v if isinstance(v, str) else float(np.asarray(v).ravel()[0]))
                  for k, v in env.items()}
        return text, flat, values

    _, _, params = elaborate(list(start.values()), "preliminary")
    target = "V" if points.current is not None else "Voc"
    model = compile_voltage(base_flat, target, ALL)

    missing: list[Diagnostic] = []

    def need(pname: str, why: str) -> float:
        value = params.get(pname, math.nan)
        if isinstance(value, float) and math.isfinite(value):
            return value
        option = {"Q": "--Q 3.5", "B": "--B 2.8571", "m": "--m 1.05", "R25": "--R25 0.04"}
        hint = f"give it with {option.get(pname, f'--set {pname}=…')}"
        missing.append(Diagnostic(
            Span("hess fit"), f"parameter '{pname}' has no value, but {why}",
            (hint + ", or copy it from a cell with --like HESS.Cells.NCA_M35A",
             "or fit m and B as well with --fit5" if pname in ("m", "B") else "")))
        return math.nan

    n = len(points)
    if points.temperature is not None:
        T = points.temperature
    else:
        T = np.full(n, need("Tref", "the data has no temperature column, so the fit is at "
                                    "Tref"))
    if points.capacity is not None:
        It = points.capacity
    else:
        It = (1.0 - points.soc) * need("Q", "the data gives the state of charge, and "
                                            "It = (1 - soc)*Q")
    current = points.current if points.current is not None else np.zeros(n)
    known = {"It": It, "T": T, "I": current}
    law = "terminal voltage V = Voc - R*I (the data has a current column)" \
        if target == "V" else "open-circuit voltage"
    for p in sorted(model.parameters | ({"m", "B"} if mode == 3 else set())):
        if p not in known:
            known[p] = need(p, f"the {law} of '{base_entry.name}' depends on it")
    if missing:
        raise HessError(list(dict.fromkeys(missing)))
    if mode == 5:  # start values (may be missing)
        known.update(m=params.get("m", math.nan), B=params.get("B", math.nan))
    if mode == 3:
        _, capacity, _ = model(dict(known, V0=0.0, K=0.0, A=0.0))
        beyond = np.flatnonzero(It >= known["m"] * capacity)
        ah = base_flat.variables["It"].unit
        if beyond.size:
            k = int(beyond[0])
            raise error(Span(points.path, int(points.lines[k]), 1),
                        f"discharged capacity {_si_to_display(It[k], ah):g} {ah} reaches m*Q(T) "
                        f"= {_si_to_display(known['m'] * capacity[k], ah):g} {ah}, where the "
                        "polarisation term "
                        "of the voltage law is infinite",
                        "check Q, raise m (--m), or fit m too with --fit5")
    result = fit_points(model, known, points.voltage, points.lines, mode, file_span)

    # the written values, rounded to `digits`, and their residuals
    units_of = {p: base_flat.variables[p].unit for p in fitted}
    units_of.update({p: base_flat.variables[p].unit for p in ALL})
    written = {}
    for p in fitted:
        lit = _number(_si_to_display(result.values[p], units_of[p]), units_of[p], digits)
        mods[p] = ast.Modification((p,), lit)
        num = lit.operand if isinstance(lit, ast.Unary) else lit
        written[p] = _display_to_si(-num.value if isinstance(lit, ast.Unary) else num.value,
                                    units_of[p])
    value, _, _ = model(dict(known, **written))
    r = value - points.voltage
    rms, max_err = float(np.sqrt(np.mean(r**2))), float(np.max(np.abs(r)))
    max_line = int(points.lines[int(np.argmax(np.abs(r)))])

    order = {v: i for i, v in enumerate(base_flat.variables)}
    mod_list = sorted(mods.values(), key=lambda m: order.get(".".join(m.path), len(order)))
    at = (f"{T[0]:g} K" if np.all(T == T[0]) else f"{T.min():g} to {T.max():g} K")
    lead = description or (f"{like_entry.node.description or like_entry.name}, OCV refitted"
                           if like_entry is not None else f"cell {name}")
    desc = (f"{lead}; hess fit: {mode}-parameter fit of {', '.join(fitted)} to {n} points of "
            f"{Path(points.path).name} at {at}: RMS residual {rms * 1e3:.3g} mV, max error "
            f"{max_err * 1e3:.3g} mV")
    text, flat, final = elaborate(mod_list, desc)
    check, _, _ = model(dict(known, **{p: final[p] for p in fitted}))
    assert np.allclose(check, value, rtol=1e-12, atol=1e-12), "the generated model differs"
    unset = [v.name for v in flat.parameters() if v.value is None]
    if "m" in result.at_bound:
        notes.append("m is at its lower bound max(It/Q(T)): the data end where the voltage "
                     "law is singular; check Q or drop the last points")
    if "B" in result.at_bound:
        notes.append("B is at its lower bound 0: the data show no exponential zone")
    if mode == 5 and result.values["m"] <= 1.0:
        notes.append(f"m = {result.values['m']:.4g} <= 1: the voltage law is singular before "
                     "the cell is empty (It = m*Q(T)); add points near the end of discharge")
    fit = CellFit(name, base_entry.name, like_entry.name if like_entry else None, points,
                  result, model, T, text, path, within, units_of, rms, max_err, max_line,
                  unset, notes)
    if write:
        write_atomic(path, text)
        fit.written = True
    return fit


def _format_value(value: float, unit: str) -> str:
    return f"{value:.{DIGITS}g}" + (f" {unit}" if unit else "")


def report(fit: CellFit) -> str:
    """What `hess fit` prints: the points, the parameters, the residuals, the file."""
    p = fit.points
    cols = ", ".join(f"{c.role} [{c.unit}]" for c in p.columns.values())
    T = fit.temperature
    at = f"T = {T[0]:g} K" if np.all(T == T[0]) else f"T = {T.min():g} to {T.max():g} K"
    lines = [f"{p.path}: {len(p)} points ({cols}), {at}"]
    if p.current is not None:
        lines.append("  voltage corrected for the IR drop: Voc = V + R*I with the cell's "
                     "R(SoC, T)")
    names = LINEAR if fit.result.mode == 3 else ALL
    fixed = [q for q in ALL if q not in names]
    lines.append(f"{fit.result.mode}-parameter fit of {', '.join(names)}"
                 + (f" ({', '.join(fixed)} given)" if fixed else
                    f" (least squares, {fit.result.evaluations} evaluations)") + ":")
    width = max(len(q) for q in names)
    for q in names:
        unit = fit.units[q]
        se = fit.result.stderr[q]
        se_text = ""
        if math.isfinite(se) and unit == "V":
            se_text = f"  ± {se * 1e3:.2g} mV"
        elif math.isfinite(se):
            se_text = f"  ± {_si_to_display(se, unit):.2g}" + (f" {unit}" if unit else "")
        lines.append(f"  {q:<{width}} = {_format_value(fit.display(q), unit)}{se_text}")
    lines.append(f"RMS residual {fit.rms * 1e3:.4g} mV, max error {fit.max_error * 1e3:.4g} mV "
                 f"({p.path}:{fit.max_line})")
    lines += [f"note: {n}" for n in fit.notes]
    if fit.unset:
        lines.append("note: still to set before the cell is used in a study: "
                     + ", ".join(fit.unset) + " (--set NAME=VALUE or --like CELL)")
    if fit.written:
        lines.append(f"wrote {fit.path}: model {fit.name} extends {fit.base}")
    return "\n".join(lines)


# ---- command line ------------------------------------------------------------------------


def add_parser(sub, common) -> None:
    """The `hess fit` subcommand (its options); ``common`` adds --lib and --debug."""
    f = sub.add_parser("fit", help="fit a cell's OCV parameters to datasheet discharge-curve "
                                   "points and write a .hess cell model",
                       description="Fit V0, K, A (--fit3, default; m and B given) or V0, K, A, "
                                   "m, B (--fit5) of the cell's open-circuit voltage to the "
                                   "points of a CSV file (columns capacity [A*h] or soc, "
                                   "voltage [V], optional current [A] and temperature [K]), "
                                   "and write a .hess cell extending the base class.")
    f.add_argument("data", metavar="DATA.csv")
    f.add_argument("--name", required=True, help="name of the cell model to write")
    mode = f.add_mutually_exclusive_group()
    mode.add_argument("--fit3", dest="mode", action="store_const", const=3,
                      help="fit V0, K, A with m and B given (default)")
    mode.add_argument("--fit5", dest="mode", action="store_const", const=5,
                      help="fit V0, K, A, m, B by bounded nonlinear least squares")
    for p, example in (("m", "1.05"), ("B", "2.8571 [1/(A*h)]"), ("Q", "3.5 [A*h]"),
                       ("R25", "0.040 [Ohm]")):
        f.add_argument(f"--{p}", nargs="+", metavar=("VALUE", "[UNIT]"),
                       help=f"parameter {p}, e.g. {example} (a plain number is in the "
                            "parameter's declared unit)")
    f.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="any other parameter of the base class, e.g. --set 'mass=0.0485 [kg]' "
                        "--set chemistry=NCA (repeatable)")
    f.add_argument("--like", metavar="CLASS", help="copy the other modifiers of this cell, "
                                                   "e.g. HESS.Cells.NCA_M35A")
    f.add_argument("--base", metavar="CLASS", default=DEFAULT_BASE,
                   help=f"cell class whose voltage law is fitted and extended (default "
                        f"{DEFAULT_BASE})")
    f.add_argument("--out", metavar="FILE.hess", help="where to write the cell (default "
                                                      "NAME.hess)")
    f.add_argument("--description", metavar="TEXT", help="start of the model's description")
    common(f)


def run(args) -> int:
    """`hess fit` from parsed arguments: fit, write, print the report."""
    settings = [(p, " ".join(getattr(args, p)), f"--{p}") for p in ("m", "B", "Q", "R25")
                if getattr(args, p) is not None]
    for item in args.set:
        pname, eq, text = item.partition("=")
        if not eq or not pname.strip():
            raise error(Span("--set"), f"cannot read '--set {item}'",
                        "write --set NAME=VALUE, e.g. --set 'mass=0.0485 [kg]'")
        settings.append((pname.strip(), text, f"--set {pname.strip()}"))
    fit = fit_cell(args.data, args.name, mode=args.mode or 3, base=args.base, like=args.like,
                   settings=settings, out=args.out, lib_paths=args.lib,
                   description=args.description)
    print(report(fit))
    return 0
