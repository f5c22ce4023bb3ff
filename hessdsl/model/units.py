"""Units: pint parses unit text once per distinct string; the checker works on small dimension maps.

Values are converted to SI at elaboration; from then on only dimensions matter, and they are
plain sorted tuples so the checker is fast and hashable. pint (slow to start) is only loaded
when a unit string is seen for the first time in a process.
"""

from __future__ import annotations

import difflib
import functools
import math
import re
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from tokenize import TokenError  # pint's tokenizer raises it on some garbage

from hessdsl import diskcache
from hessdsl.diagnostics import Span, error

Dims = tuple[tuple[str, Fraction], ...]
DIMENSIONLESS: Dims = ()

# Names that engineers write and pint spells differently; and the currency the cost models use.
_EXTRA_DEFINITIONS = (
    "Ohm = ohm",
    "USD = [currency]",
    "EUR = [currency_eur]",
)

# For messages: dimensions shown with a familiar SI name when there is one.
_NAMED = {
    "V": "V", "A": "A", "W": "W", "J": "J", "Ohm": "Ohm", "C": "C", "N": "N", "kg": "kg",
    "m": "m", "s": "s", "K": "K", "N*m": "N*m", "m/s": "m/s", "m/s^2": "m/s^2", "1/s": "1/s",
    "W/K": "W/K", "J/K": "J/K", "J/(kg*K)": "J/(kg*K)", "USD": "USD", "USD/s": "USD/s",
    "1/C": "1/C", "V/K": "V/K", "1/K": "1/K", "kg/m^3": "kg/m^3", "m^2": "m^2", "W/kg": "W/kg",
    "J/kg": "J/kg", "USD/J": "USD/J",
}


@functools.cache
def registry():
    import pint  # heavy: only for a unit not read before (see the cache folder)

    reg = pint.UnitRegistry(autoconvert_offset_to_baseunit=True)
    for definition in _EXTRA_DEFINITIONS:
        reg.define(definition)
    return reg


def _to_dims(dimensionality) -> Dims:
    return tuple(sorted((str(k), Fraction(v).limit_denominator(1000))
                        for k, v in dict(dimensionality).items() if v != 0))


@dataclass(frozen=True)
class UnitInfo:
    """How to turn a number written in this unit into SI: si = value*factor + offset."""

    text: str
    factor: float
    offset: float
    dims: Dims


_INTEGER_LITERAL = re.compile(r"(?<![\w.])(\d+)(?![\w.])")


@functools.cache
def _parse(text: str) -> UnitInfo | str:
    """UnitInfo, or an error message string (cached either way, and on disk: a run whose
    units were all read before never loads pint, 0.4 s)."""
    known = _known()
    if text not in known:
        known[text] = _parse_with_pint(text)
        diskcache.store_pickle("units", _known_key(), known)
    return known[text]


@functools.cache
def _known_key() -> str:
    """What a unit's reading depends on: pint's code and this module (its definitions)."""
    return diskcache.digest(diskcache.installed("pint"), diskcache.source_digest(Path(__file__)))


@functools.cache
def _known() -> dict[str, UnitInfo | str]:
    """Every unit text read before (on disk), filled as new ones are read."""
    known = diskcache.load_pickle("units", _known_key())
    return known if isinstance(known, dict) else {}


def _parse_with_pint(text: str) -> UnitInfo | str:
    import pint  # heavy: only for a unit not read before (see the cache folder)

    reg = registry()
    # pint evaluates integer literals exactly: '10^10^10' would compute a 10-billion-digit
    # integer (a hang); as floats it overflows at once and is reported
    pint_text = _INTEGER_LITERAL.sub(r"\1.0", text)
    try:
        one = reg.Quantity(1.0, pint_text) if text.strip() not in ("", "1") else \
            reg.Quantity(1.0)
        zero = reg.Quantity(0.0, pint_text) if text.strip() not in ("", "1") else \
            reg.Quantity(0.0)
        base_one = one.to_base_units()
        base_zero = zero.to_base_units()
        offset = float(base_zero.magnitude)
        factor = float(base_one.magnitude) - offset
        dims = _to_dims(base_one.dimensionality)  # Fraction() of an inf/NaN exponent raises
    except pint.errors.UndefinedUnitError as err:
        return f"unknown unit {err.unit_names[0] if err.unit_names else text!r}"
    except (pint.errors.PintError, AttributeError, TypeError, ValueError, SyntaxError,
            TokenError, ZeroDivisionError, KeyError, IndexError, AssertionError,
            OverflowError, RecursionError) as err:  # pint on garbage like 'm^-' or 'm^1e999'
        return f"cannot read unit {text!r} ({type(err).__name__})"
    if not (math.isfinite(factor) and math.isfinite(offset)):
        return f"cannot read unit {text!r} (its scale {factor:g} is not a finite number)"
    return UnitInfo(text, factor, offset, dims)



COMMON_UNITS = ("V", "mV", "kV", "MV", "A", "mA", "kA", "A*h", "mA*h", "Ohm", "mOhm", "kOhm",
                "MOhm", "W", "mW", "kW", "MW", "GW", "kW*h", "W*h", "MW*h", "J", "kJ", "MJ",
                "kg", "g", "m", "mm", "km", "s", "ms", "h", "min", "K", "degC", "N", "kN",
                "N*m", "rad/s", "m/s", "km/h", "m/s^2", "F", "USD")


def _spelling_key(text: str) -> str:
    """A unit as letters only, case folded: 'KWh', 'kwh' and 'kW*h' share the key 'kwh'."""
    return re.sub(r"[\s*·.]", "", text).casefold()


def _size(text: str) -> str:
    """What a unit is in SI, for a hint that may change the magnitude: 'mV' → '0.001 V'."""
    info = _parse(text)
    if not isinstance(info, UnitInfo):
        return text
    return f"{info.factor:g} {_named_dims().get(info.dims) or _base_text(info.dims)}"


def suggest_unit(bad: str) -> str:
    """A hint for a misspelt unit that never changes its magnitude silently.

    The same letters in another case or without the '*' (``KWh`` → ``kW*h``) come first; when
    they match units of different sizes (``mv``: ``mV`` or ``MV``) each is given with its
    size. Otherwise near spellings are offered, each with its size: a one-letter slip can be a
    factor of 1000 (``W*h`` for ``kW*h``)."""
    key = _spelling_key(bad)
    same = [u for u in COMMON_UNITS if _spelling_key(u) == key]
    if len(same) == 1:
        return f"did you mean '{same[0]}'?"
    if not same:
        same = difflib.get_close_matches(bad, COMMON_UNITS, n=3, cutoff=0.6)
    if not same:
        return ""
    return "did you mean " + " or ".join(f"'{u}' ({_size(u)})" for u in same) + "?"


def unit(text: str, span: Span) -> UnitInfo:
    """Parse a unit string (cached); an unknown unit is a user error at ``span``."""
    result = _parse(text)
    if isinstance(result, str):
        bad = result.split("'")[1] if "'" in result else text
        raise error(span, result, suggest_unit(bad))
    return result


def mul(a: Dims, b: Dims) -> Dims:
    acc: dict[str, Fraction] = dict(a)
    for k, v in b:
        acc[k] = acc.get(k, Fraction(0)) + v
    return tuple(sorted((k, v) for k, v in acc.items() if v != 0))


def power(a: Dims, exponent: Fraction) -> Dims:
    return tuple((k, v * exponent) for k, v in a if v * exponent != 0)


def div(a: Dims, b: Dims) -> Dims:
    return mul(a, power(b, Fraction(-1)))


_SYMBOL = {"[length]": "m", "[mass]": "kg", "[time]": "s", "[current]": "A",
           "[temperature]": "K", "[substance]": "mol", "[luminosity]": "cd",
           "[currency]": "USD", "[currency_eur]": "EUR"}


def _base_text(d: Dims) -> str:
    def term(k, v):
        s = _SYMBOL.get(k, k)
        return s if v == 1 else (f"{s}^{v}" if v.denominator == 1 else f"{s}^({v})")

    num = [term(k, v) for k, v in d if v > 0]
    den = [term(k, -v) for k, v in d if v < 0]
    text = "*".join(num) or "1"
    if den:
        text += "/" + (den[0] if len(den) == 1 else "(" + "*".join(den) + ")")
    return text


@functools.cache
def _named_dims() -> dict[Dims, str]:
    out: dict[Dims, str] = {}
    for text in _NAMED:
        info = _parse(text)
        if isinstance(info, UnitInfo) and info.dims not in out:
            out[info.dims] = text
    return out


def describe(d: Dims) -> str:
    """Human text for a dimension: 'V', or 'kg*m^2/(A*s^3)' when it has no common name."""
    if not d:
        return "1 (dimensionless)"
    named = _named_dims().get(d)
    base = _base_text(d)
    return f"{named}" if named and named == base else (f"{named} = {base}" if named else base)


# Units in which engineers read SI quantities in messages (energies in kWh, powers in kW).
_READ_AS = {"J": "kW*h", "W": "kW"}


def shown(x: float, unit_text: str, span: Span) -> str:
    """An SI value in its declared unit for messages (joules and watts as kWh and kW):
    -2.16e8 J → '-60 kW*h'."""
    unit_text = _READ_AS.get(unit_text, unit_text)
    if not unit_text:
        return f"{x:.6g}"
    info = unit(unit_text, span)
    return f"{(x - info.offset) / info.factor:.6g} {unit_text}"
