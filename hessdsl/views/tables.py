"""Plain-text tables for the terminal, read from the result store."""

from __future__ import annotations

from collections.abc import Iterable

from hessdsl.results.store import Results, efficiencies, objective_unit, store_efficiency


def _fmt(x, spec: str) -> str:
    """``format(x, spec)``, or '-' in the same width when there is no value."""
    return format(x, spec) if x is not None else format("-", f">{spec.split('.')[0]}")


# marks a store's throughput efficiency in the table's place of its net-energy ratio
THROUGH = "†"


def _store_efficiency(e: dict, store: str) -> str:
    """A store's efficiency in the table (results.store.store_efficiency), its throughput
    efficiency marked THROUGH."""
    value, through = store_efficiency(e, store)
    if value is None:
        return _fmt(None, "7.4f")
    return f"{value:6.4f}{THROUGH}" if through else f"{value:7.4f}"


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


def _combination(results: Results, pair) -> str:
    """'NCA_M35A + NMC_VTC4' (a cell per store), then the other swept values."""
    cells = results.cells_in(pair)
    return " ".join([" + ".join(pair[:cells]), *pair[cells:]])


def _gamma(g, spec: str) -> str:
    return _fmt(g, spec)


def pair_table(results: Results) -> str:
    """One block per cell combination: optimum γ*, J_E*, J_TCO*, masses, Table IV
    efficiencies, the per-store columns named by the topology's stores."""
    described = ", ".join(cycle_text(c) for c in results.cycles)
    lines = [f"{results.study}: objective {results.objective}, "
             f"cycle{'s' if len(results.cycles) > 1 else ''} {described}", ""]
    width = max([28] + [len(_combination(results, p)) for p in results.pairs()])
    # an objective the study writes has a total of its own, in a column of its own
    own = results.objective.written
    total = f"J* {objective_unit(results.objective)[0]}"
    header = None
    for pair in results.pairs():
        pts = results.points_of(pair)
        stores = pts[0].store_names
        if stores != header:  # a header per set of stores (a topology sweep changes them)
            header = stores
            np_head = "N_p " + "/".join(stores)
            head = (f"{'combination':<{width}} {'γ*':>5} {'J_E kWh':>9} {'J_TCO USD':>10} "
                    f"{'cells kg':>8} {np_head:>9} "
                    + " ".join(f"{'ΔSoC ' + s:>8}" for s in stores) + " "
                    + " ".join(f"{'eff ' + s:>7}" for s in stores)
                    + f" {'eff dc':>7} {'eff em':>7} {'feasible γ':>12}"
                    + (f" {total:>12}" if own else ""))
            lines += [head, "-" * len(head)]
        best = results.optimum(pair)
        name = _combination(results, pair)
        feasible = [p.gamma for p in pts if p.feasible and p.gamma is not None]
        span = f"{min(feasible):g}..{max(feasible):g}" if feasible else \
            ("none" if not any(p.feasible for p in pts) else "-")
        if best is None:
            lines.append(f"{name:<{width}} no feasible design: {results.binding_reason(pair)}")
            continue
        m, e = best.metrics, efficiencies(best)
        counts = "/".join(str(int(m[f"Np_{s}"])) for s in stores)
        lead = len(str(int(m[f"Np_{stores[0]}"])))
        counts = " " * max(0, 4 - lead) + counts
        lines.append(
            f"{name:<{width}} {_gamma(best.gamma, '5.2f')} {m['J_E_kWh']:>9.4f} "
            f"{m['J_TCO_usd']:>10.0f} {m['mass_cells_kg']:>8.1f} {counts:<9} "
            + " ".join(f"{m[f'dSoC_{s}']:>8.3f}" for s in stores) + " "
            + " ".join(_store_efficiency(e, s) for s in stores)
            + f" {_fmt(e['eff_dc'], '7.4f')} {_fmt(e['eff_em'], '7.4f')} {span:>12}"
            + (f" {m['J']:>12.6g}" if own else ""))
    if any(THROUGH in line for line in lines):
        lines += ["", f"{THROUGH} throughput efficiency (1 - losses / energy through the "
                      "open-circuit voltage, both ways), where the",
                  "  net-energy ratio E_t/E_ec of Table IV is none: the store ends where it "
                  "began (charge-sustaining) or gains energy"]
    matrix = optimum_matrix(results)
    if matrix:
        lines += ["", matrix]
    t = results.timings
    if t:
        lines += ["", f"timing: parse {t['parse']:.2f} s, compile {t['compile']:.2f} s, "
                      f"solve {t['solve']:.2f} s"
                      + (f" ({results.reused} of {len(results.points)} designs had the "
                         f"inputs of one solved before: not solved again)"
                         if results.reused else "")]
    lines += [f"kernel: {kernel} for {n} design run{'s' if n != 1 else ''}"
              + (f" ({why})" if why else "") for (kernel, why), n in results.kernels.items()]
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
    decimals = gamma_decimals(p.gamma for p in results.points if p.gamma is not None)
    unit = objective_unit(results.objective)[0]
    spec = {"kWh": ".4f", "USD": ".0f"}.get(unit, ".6g")
    rows = [[" ".join(rest)] for rest in rests]
    for r, rest in enumerate(rests):
        for cell in cells:
            pair = (*cell, *rest)
            best = results.optimum(pair) if pair in pairs else None
            gamma = "" if best is None or best.gamma is None else \
                f"γ* {best.gamma:.{decimals}f}  "
            rows[r].append("-" if best is None else
                           f"{gamma}{format(best.metrics[key], spec)} {unit}")
    head = ["", *[" + ".join(cell) for cell in cells]]
    widths = [max(len(x) for x in col) for col in zip(head, *rows, strict=True)]
    line = "  ".join
    out = [f"optimum by {' and '.join(sorted({x.split('=')[0] for r in rests for x in r}))}",
           line(h.ljust(w) for h, w in zip(head, widths, strict=True)).rstrip()]
    out += [line(c.ljust(w) if i == 0 else c.rjust(w)
                 for i, (c, w) in enumerate(zip(row, widths, strict=True))) for row in rows]
    return "\n".join(out)


def point_table(results: Results) -> str:
    """Every design point, compact: γ, feasibility, J_E, J_TCO, mass, ΔSoC of each store."""
    lines = []
    for pair in results.pairs():
        stores = results.points_of(pair)[0].store_names
        lines += ["", _combination(results, pair),
                  f"{'γ':>6} {'J_E kWh':>9} {'J_TCO USD':>10} {'cells kg':>8} "
                  + " ".join(f"{'ΔSoC ' + s:>8}" for s in stores) + "  note"]
        for p in results.points_of(pair):
            mass = p.metrics["mass_cells_kg"]
            if p.feasible:
                m = p.metrics
                lines.append(f"{_gamma(p.gamma, '6.3f')} {m['J_E_kWh']:>9.4f} "
                             f"{m['J_TCO_usd']:>10.0f} {mass:>8.1f} "
                             + " ".join(f"{m[f'dSoC_{s}']:>8.3f}" for s in stores))
            else:
                lines.append(f"{_gamma(p.gamma, '6.3f')} {'-':>9} {'-':>10} {mass:>8.1f} "
                             + " ".join(f"{'-':>8}" for _ in stores)
                             + f"  infeasible: {p.reason}")
    return "\n".join(lines)
