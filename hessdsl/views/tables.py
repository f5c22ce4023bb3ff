"""Plain-text tables for the terminal, read from the result store."""

from __future__ import annotations

from collections.abc import Iterable

from hessdsl.results.store import Results, efficiencies


def _fmt(x, spec: str) -> str:
    """``format(x, spec)``, or '-' in the same width when there is no value."""
    return format(x, spec) if x is not None else format("-", f">{spec.split('.')[0]}")


def gamma_decimals(gammas: Iterable[float]) -> int:
    """Fewest decimals (at least 2) that write every γ of the sweep exactly."""
    values = list(gammas)
    for d in range(2, 10):
        if all(abs(round(g, d) - g) < 1e-9 for g in values):
            return d
    return 10


def cycle_text(c: dict) -> str:
    """'WLTC3b x5 (116.3 km, 9000 s, 9000 steps)'."""
    return (f"{c['name']} x{c['repeat']} ({c['distance_km']:.1f} km, {c['duration_s']:.0f} s, "
            f"{c['steps']} steps)")


def pair_table(results: Results) -> str:
    """One block per cell pair: optimum γ*, J_E*, J_TCO*, masses, Table IV efficiencies."""
    described = ", ".join(cycle_text(c) for c in results.cycles)
    lines = [f"{results.study}: objective {results.objective}, "
             f"cycle{'s' if len(results.cycles) > 1 else ''} {described}", ""]
    head = (f"{'pair':<28} {'γ*':>5} {'J_E kWh':>9} {'J_TCO USD':>10} {'cells kg':>8} "
            f"{'Np hp/he':>9} {'ΔSoC hp':>8} {'ΔSoC he':>8} {'eff hp':>7} {'eff he':>7} "
            f"{'eff dc':>7} {'eff em':>7} {'feasible γ':>12}")
    width = max([28] + [len(" ".join([f"{p[0]} + {p[1]}", *p[2:]])) for p in results.pairs()])
    head = head.replace(f"{'pair':<28}", f"{'combination':<{width}}")
    lines += [head, "-" * len(head)]
    for pair in results.pairs():
        pts = results.points_of(pair)
        best = results.optimum(pair)
        name = " ".join([f"{pair[0]} + {pair[1]}", *pair[2:]])
        feasible = [p.gamma for p in pts if p.feasible]
        span = f"{min(feasible):g}..{max(feasible):g}" if feasible else "none"
        if best is None:
            lines.append(f"{name:<{width}} no feasible design: {results.binding_reason(pair)}")
            continue
        m, e = best.metrics, efficiencies(best)
        lines.append(
            f"{name:<{width}} {best.gamma:>5.2f} {m['J_E_kWh']:>9.4f} {m['J_TCO_usd']:>10.0f} "
            f"{m['mass_cells_kg']:>8.1f} {int(m['Np_hp']):>4}/{int(m['Np_he']):<4} "
            f"{m['dSoC_hp']:>8.3f} {m['dSoC_he']:>8.3f} {_fmt(e['eff_hp'], '7.4f')} "
            f"{_fmt(e['eff_he'], '7.4f')} {_fmt(e['eff_dc'], '7.4f')} "
            f"{_fmt(e['eff_em'], '7.4f')} {span:>12}")
    matrix = optimum_matrix(results)
    if matrix:
        lines += ["", matrix]
    t = results.timings
    if t:
        lines += ["", f"timing: parse {t['parse']:.2f} s, compile {t['compile']:.2f} s, "
                      f"solve {t['solve']:.2f} s"]
    return "\n".join(lines)


def optimum_matrix(results: Results) -> str:
    """The optima side by side when more than γ and the cells is swept: a row per combination
    of the other swept values (cycle=…, E_tot=…), a column per cell pair, γ* and the
    objective in each cell ('' when nothing else is swept)."""
    pairs = results.pairs()
    cells, rests = results.grid()
    if rests == [()]:
        return ""
    key = results.key_metric()
    decimals = gamma_decimals(p.gamma for p in results.points)
    unit = "USD" if key == "J_TCO_usd" else "kWh"
    spec = ".0f" if key == "J_TCO_usd" else ".4f"
    rows = [[" ".join(rest)] for rest in rests]
    for r, rest in enumerate(rests):
        for cell in cells:
            pair = (*cell, *rest)
            best = results.optimum(pair) if pair in pairs else None
            rows[r].append("-" if best is None else
                           f"γ* {best.gamma:.{decimals}f}  {format(best.metrics[key], spec)} "
                           f"{unit}")
    head = ["", *[f"{he} + {hp}" for he, hp in cells]]
    widths = [max(len(x) for x in col) for col in zip(head, *rows, strict=True)]
    line = "  ".join
    out = [f"optimum by {' and '.join(sorted({x.split('=')[0] for r in rests for x in r}))}",
           line(h.ljust(w) for h, w in zip(head, widths, strict=True)).rstrip()]
    out += [line(c.ljust(w) if i == 0 else c.rjust(w)
                 for i, (c, w) in enumerate(zip(row, widths, strict=True))) for row in rows]
    return "\n".join(out)


def point_table(results: Results) -> str:
    """Every design point, compact: γ, feasibility, J_E, J_TCO, mass, ΔSoC."""
    lines = []
    for pair in results.pairs():
        lines += ["", " ".join([f"{pair[0]} + {pair[1]}", *pair[2:]]),
                  f"{'γ':>6} {'J_E kWh':>9} {'J_TCO USD':>10} {'cells kg':>8} {'ΔSoC hp':>8} "
                  f"{'ΔSoC he':>8}  note"]
        for p in results.points_of(pair):
            if p.feasible:
                m = p.metrics
                lines.append(f"{p.gamma:>6.3f} {m['J_E_kWh']:>9.4f} {m['J_TCO_usd']:>10.0f} "
                             f"{m['mass_cells_kg']:>8.1f} {m['dSoC_hp']:>8.3f} "
                             f"{m['dSoC_he']:>8.3f}")
            else:
                mass = p.metrics["mass_cells_kg"]
                lines.append(f"{p.gamma:>6.3f} {'-':>9} {'-':>10} {mass:>8.1f} {'-':>8} "
                             f"{'-':>8}  infeasible: {p.reason}")
    return "\n".join(lines)
