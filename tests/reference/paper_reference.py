"""Independent plain-numpy reference implementation of the paper study.

Written directly from ``shared/spec/paper-study.md`` (section numbers below
refer to it).  It is test code: every constant is written inline on purpose,
so the product (which reads them from ``.hess`` files) can be cross-checked
against numbers that were typed in a second, independent time.

This module must never import ``hessdsl``.

Units (paper units, as in the spec):
    charge It, Q ........ Ah        current I ........... A
    voltage ............. V         resistance .......... Ohm
    temperature ......... K         mass ................ kg
    power ............... W         energy (internal) ... J (reported in kWh / Wh
                                                          where the name says so)
    time ................ s         distance ............ m (d_c reported in km)
    energy density ...... Wh/kg     power density ....... W/kg
    cost ................ USD/kWh   (pack price), J_Q = 0.32 USD/kWh

Sign convention: I > 0 and P > 0 mean discharging (power leaving the pack).
"""

# Physics notation (I for current) is kept on purpose.
# ruff: noqa: E741

import math

import numpy as np

# ---------------------------------------------------------------------------
# §4 Cells
# ---------------------------------------------------------------------------

#: Parameters common to all four cells (§4).
COMMON = {
    "m": 1.05,  # Tremblay/Song exponent-zone factor (-)
    "dV0dT": 1e-4,  # V/K
    "alpha_K": 1000.0,  # K
    "alpha_Q": 5e-4,  # 1/K
    "c_R": 0.5,  # -
    "alpha_R": 2000.0,  # K
    "c_p": 1000.0,  # J/(kg K)
}

T_REF = 298.15  # K
T_AMB = 298.15  # K (coolant / ambient, also the initial temperature)


def _cell(**kw):
    c = dict(COMMON)
    c.update(kw)
    # derived (§4): P_cell,max = power density * mass;
    # I_max (discharge) = power density * mass / V_nom.  The spec table shows
    # this value rounded (7.02, 29.95, 119.5, 224.0 A); the formula is used here.
    c["P_max"] = c["p_density"] * c["mass"]  # W
    c["I_max"] = c["P_max"] / c["V_nom"]  # A
    return c


#: The four cells of §4.  Keys: Q (Ah), V_nom/V_max/V_min (V), V0, K, A (V),
#: B (1/Ah), R25 (Ohm), mass (kg), e_density (Wh/kg), p_density (W/kg),
#: I_min (A, charge limit, negative), N_cycles (cycle life to SoH 0.8),
#: kappa (W/K per cell), cost (USD/kWh of pack energy), plus COMMON and the
#: derived P_max (W) and I_max (A).
CELLS = {
    "NCA_M35A": _cell(  # Molicel INR-18650-M35A
        Q=3.5,
        V_nom=3.6,
        V_max=4.2,
        V_min=2.5,
        V0=3.7111,
        K=-0.03386,
        A=0.5227,
        B=2.8571,
        R25=0.040,
        mass=0.0485,
        e_density=260.0,
        p_density=521.0,
        I_min=-3.5,
        N_cycles=400.0,
        kappa=0.05,
        cost=140.0,
    ),
    "NMC_VTC4": _cell(  # Sony US18650VTC4
        Q=2.1,
        V_nom=3.6,
        V_max=4.2,
        V_min=2.5,
        V0=3.7343,
        K=-0.03021,
        A=0.4959,
        B=4.7619,
        R25=0.020,
        mass=0.0437,
        e_density=173.0,
        p_density=2467.0,
        I_min=-4.2,
        N_cycles=500.0,
        kappa=0.05,
        cost=160.0,
    ),
    "LFP_ANR26650M1B": _cell(  # Lithium Werks ANR26650M1B
        Q=2.5,
        V_nom=3.3,
        V_max=3.6,
        V_min=2.0,
        V0=3.3491,
        K=-0.02615,
        A=0.1271,
        B=4.0,
        R25=0.008,
        mass=0.0757,
        e_density=109.0,
        p_density=5211.0,
        I_min=-10.0,
        N_cycles=4000.0,
        kappa=0.08,
        cost=110.0,
    ),
    "LTO32140": _cell(  # ELB/Yinglong LTO32140
        Q=15.0,
        V_nom=2.3,
        V_max=2.8,
        V_min=1.5,
        V0=2.3597,
        K=-0.02189,
        A=0.3122,
        B=0.66667,
        R25=0.0015,
        mass=0.448,
        e_density=77.0,
        p_density=1150.0,
        I_min=-150.0,
        N_cycles=20000.0,
        kappa=0.30,
        cost=450.0,
    ),
}

SOH_EOL = 0.8


def _c(cell):
    return CELLS[cell] if isinstance(cell, str) else cell


def ocv(cell, It_Ah, T):
    """Cell open-circuit voltage V_oc(It, T) in V (§4)."""
    c = _c(cell)
    It = np.asarray(It_Ah, dtype=float)
    T = np.asarray(T, dtype=float)
    V0_T = c["V0"] + c["dV0dT"] * (T - T_REF)
    K_T = c["K"] * np.exp(c["alpha_K"] * (1.0 / T - 1.0 / T_REF))
    Q_T = c["Q"] * (1.0 + c["alpha_Q"] * (T - T_REF))
    mQ = c["m"] * Q_T
    return V0_T + K_T * mQ / (mQ - It) + c["A"] * np.exp(-c["B"] * It)


def resistance(cell, It_Ah, T):
    """Cell internal resistance R(SoC, T) in Ohm, SoC = 1 - It/Q (nominal Q)."""
    c = _c(cell)
    It = np.asarray(It_Ah, dtype=float)
    T = np.asarray(T, dtype=float)
    soc = 1.0 - It / c["Q"]
    return (
        c["R25"]
        * (1.0 + c["c_R"] * (1.0 - soc) ** 2)
        * np.exp(c["alpha_R"] * (1.0 / T - 1.0 / T_REF))
    )


def terminal_voltage(cell, It_Ah, T, I):
    """Cell terminal voltage V = V_oc - R*I (I > 0 discharging)."""
    return ocv(cell, It_Ah, T) - resistance(cell, It_Ah, T) * np.asarray(I, dtype=float)


def dT_dt(cell, It_Ah, T, I):
    """Cell temperature rate in K/s: m c_p dT/dt = R I^2 - kappa (T - T_amb)."""
    c = _c(cell)
    I = np.asarray(I, dtype=float)
    T = np.asarray(T, dtype=float)
    P_loss = resistance(cell, It_Ah, T) * I**2
    return (P_loss - c["kappa"] * (T - T_AMB)) / (c["mass"] * c["c_p"])


def ageing_constants(cell):
    """(a_cy, b_cy) of §6: b_cy = 0.1/Q (1/A), a_cy = (1-SoH_EoL)/(2 N exp(b_cy Q))."""
    c = _c(cell)
    b_cy = 0.1 / c["Q"]
    a_cy = (1.0 - SOH_EOL) / (2.0 * c["N_cycles"] * math.exp(b_cy * c["Q"]))
    return a_cy, b_cy


def ddelta_dt(cell, I):
    """Normalised degradation rate in 1/s (§6), I = cell current in A."""
    c = _c(cell)
    a_cy, b_cy = ageing_constants(c)
    absI = np.abs(np.asarray(I, dtype=float))
    return a_cy * np.exp(b_cy * absI) * absI / ((1.0 - SOH_EOL) * c["Q"] * 3600.0)


def dIt_dt(I):
    """Discharged-charge rate in Ah/s for a cell current I in A."""
    return np.asarray(I, dtype=float) / 3600.0


# ---------------------------------------------------------------------------
# §1 Drive cycle
# ---------------------------------------------------------------------------


def read_cycle(path):
    """Read columns cycSecs, cycMps of a FASTSim cycle CSV -> (t [s], v [m/s])."""
    with open(path, encoding="utf-8-sig", newline="") as fh:
        lines = [ln.strip() for ln in fh.read().splitlines()]
    lines = [ln for ln in lines if ln]
    header = [h.strip() for h in lines[0].split(",")]
    it, iv = header.index("cycSecs"), header.index("cycMps")
    t, v = [], []
    for ln in lines[1:]:
        cols = ln.split(",")
        t.append(float(cols[it]))
        v.append(float(cols[iv]))
    return np.array(t), np.array(v)


def repeat_cycle(t, v, n):
    """Concatenate n copies; each copy after the first drops its first sample
    and is shifted in time so that it starts at the previous copy's end."""
    t = np.asarray(t, dtype=float)
    v = np.asarray(v, dtype=float)
    ts, vs = [t], [v]
    end = t[-1]
    for _ in range(1, n):
        ts.append(t[1:] - t[0] + end)
        vs.append(v[1:])
        end = ts[-1][-1]
    return np.concatenate(ts), np.concatenate(vs)


# ---------------------------------------------------------------------------
# §2-3 Vehicle and motor
# ---------------------------------------------------------------------------

P_EM_MAX = 239e3  # W


def vehicle_power(t, v, m_cells_kg, grade=None):
    """Per-interval quantities of the backward vehicle + motor model.

    Returns a dict of arrays of length N-1: dt, v_mean, a, F, tau_m, omega_m,
    P_shaft, P_loss_em, P_em (W) plus scalar m (kg).  P_loss_em and P_em are 0
    while v_mean == 0 (motor off).  P_em is clipped below at -P_em,max.
    """
    t = np.asarray(t, dtype=float)
    v = np.asarray(v, dtype=float)
    m = 1380.0 + m_cells_kg  # glider + cells (kg)
    g = 9.81
    rho = 1.2
    CdA = 0.23 * 2.22
    c_rr = 0.009
    r_w = 0.334
    gear = 9.0
    eta_gb = 0.97

    dt = np.diff(t)
    v_mean = 0.5 * (v[:-1] + v[1:])
    a = np.diff(v) / dt
    if grade is None:
        grade_mean = np.zeros_like(v_mean)
    else:
        grade = np.asarray(grade, dtype=float)
        grade_mean = 0.5 * (grade[:-1] + grade[1:])
    moving = v_mean > 0
    F = (
        m * a
        + 0.5 * rho * CdA * v_mean**2
        + np.where(moving, c_rr * m * g, 0.0)
        + m * g * np.sin(np.arctan(grade_mean))
    )
    tau_w = F * r_w
    omega_m = v_mean / r_w * gear
    tau_m = np.where(tau_w > 0, tau_w / (gear * eta_gb), tau_w * eta_gb / gear)
    P_shaft = tau_m * omega_m

    k_c, k_i, k_w, C_0 = 0.05, 0.2, 1e-6, 300.0
    loss = k_c * tau_m**2 + k_i * omega_m + k_w * omega_m**3 + C_0
    P_loss_em = np.where(moving, loss, 0.0)
    P_em = np.where(moving, P_shaft + loss, 0.0)
    P_em = np.maximum(P_em, -P_EM_MAX)
    return {
        "dt": dt,
        "v_mean": v_mean,
        "a": a,
        "F": F,
        "tau_m": tau_m,
        "omega_m": omega_m,
        "P_shaft": P_shaft,
        "P_loss_em": P_loss_em,
        "P_em": P_em,
        "m": m,
    }


# ---------------------------------------------------------------------------
# §5 Sizing
# ---------------------------------------------------------------------------

ETA_DC = 0.98


def ceil_tol(x):
    """ceil, but a value within 1e-9 of an integer counts as that integer."""
    r = round(x)
    if abs(x - r) <= 1e-9:
        return int(r)
    return int(math.ceil(x))


def sizing(he, hp, gamma, E_tot_Wh=60e3, V_design=400.0):
    """Pack sizes and the design power constraint for one gamma (hp share)."""
    out = {"he": he, "hp": hp, "gamma": float(gamma)}
    for key, name, share in (("hp", hp, gamma), ("he", he, 1.0 - gamma)):
        c = CELLS[name]
        Ns = ceil_tol(V_design / c["V_max"])
        Np = ceil_tol(share * E_tot_Wh / (Ns * c["V_nom"] * c["Q"]))
        E_pack_Wh = Ns * Np * c["V_nom"] * c["Q"]
        out["Ns_" + key] = Ns
        out["Np_" + key] = Np
        out["mass_" + key] = Ns * Np * c["mass"]  # kg
        out["P_max_" + key] = Ns * Np * c["P_max"]  # W
        out["E_pack_" + key + "_Wh"] = E_pack_Wh
        out["J_b_" + key] = c["cost"] * E_pack_Wh / 1000.0  # USD
    out["mass"] = out["mass_hp"] + out["mass_he"]
    avail = ETA_DC * out["P_max_he"] + out["P_max_hp"]
    out["P_available"] = avail
    out["power_ok"] = bool(P_EM_MAX <= avail)
    out["power_reason"] = (
        None
        if out["power_ok"]
        else (
            f"power constraint: P_em,max = {P_EM_MAX:.1f} W > "
            f"eta_dc*P_he,max + P_hp,max = {avail:.1f} W"
        )
    )
    return out


# ---------------------------------------------------------------------------
# §6 Power split
# ---------------------------------------------------------------------------


def current_from_power(Voc, R, P):
    """Pack (or cell) current for terminal power P: the smaller root of
    P = (Voc - R I) I, i.e. I = (Voc - sqrt(Voc^2 - 4 R P)) / (2 R).
    Written in the algebraically identical, cancellation-free form
    I = 2 P / (Voc + sqrt(Voc^2 - 4 R P)).  NaN when there is no real root."""
    Voc = np.asarray(Voc, dtype=float)
    R = np.asarray(R, dtype=float)
    P = np.asarray(P, dtype=float)
    disc = Voc**2 - 4.0 * R * P
    with np.errstate(invalid="ignore"):
        root = np.sqrt(np.where(disc >= 0, disc, np.nan))
    return 2.0 * P / (Voc + root)


def p_he_from_p_dc(P_dc):
    """he-pack terminal power from the bus-side converter power (§6 sign rule)."""
    P_dc = np.asarray(P_dc, dtype=float)
    return np.where(P_dc >= 0, P_dc / ETA_DC, P_dc * ETA_DC)


def p_dc_from_p_he(P_he):
    """Inverse of p_he_from_p_dc (monotone increasing)."""
    return P_he * ETA_DC if P_he >= 0 else P_he / ETA_DC


def cell_current_bounds(cell, It, T, dt):
    """Cell current interval [I_lo, I_hi] (A) allowed by §6 for one step.

    upper: I <= I_max; V >= V_min  <=>  I <= (Voc - V_min)/R;
           SoC >= 0 after the step  <=>  I <= (Q - It)*3600/dt;
           real root of the power->current map  <=>  I <= Voc/(2R).
    lower: I >= I_min; V <= V_max  <=>  I >= (Voc - V_max)/R;
           SoC <= 1 after the step  <=>  I >= -It*3600/dt.
    """
    c = _c(cell)
    voc = float(ocv(c, It, T))
    r = float(resistance(c, It, T))
    I_hi = min(c["I_max"], (voc - c["V_min"]) / r, (c["Q"] - It) * 3600.0 / dt, voc / (2.0 * r))
    I_lo = max(c["I_min"], (voc - c["V_max"]) / r, -It * 3600.0 / dt)
    return I_lo, I_hi


def pack_power_bounds(cell, Ns, Np, It, T, dt):
    """Terminal power interval [P_lo, P_hi] (W) of a pack, or None if empty.

    A pack with Np = 0 does not exist: its power must be 0, interval [0, 0].
    Pack power P(I_cell) = Ns Np (Voc_c I_cell - R_c I_cell^2) is increasing
    for I_cell <= Voc_c/(2 R_c), so the current interval maps to the ends.
    """
    if Np == 0:
        return 0.0, 0.0
    c = _c(cell)
    I_lo, I_hi = cell_current_bounds(c, It, T, dt)
    if I_lo > I_hi:
        return None
    voc = float(ocv(c, It, T))
    r = float(resistance(c, It, T))
    P_lo = Ns * Np * (voc * I_lo - r * I_lo**2)
    P_hi = Ns * Np * (voc * I_hi - r * I_hi**2)
    return P_lo, P_hi


def admissible_interval(design, It_hp, T_hp, It_he, T_he, P_em, dt):
    """Bounds [lo, hi] on P_dc (W) for one step, and a reason if empty.

    hp: P_hp = P_em - P_dc in [Php_lo, Php_hi]  ->  P_dc in [P_em-Php_hi, P_em-Php_lo]
    he: P_he in [Phe_lo, Phe_hi]  ->  P_dc in [g(Phe_lo), g(Phe_hi)], g the
        inverse sign rule (P_dc = eta*P_he for P_he >= 0, P_he/eta otherwise).
    Returns (lo, hi, None) or (nan, nan, reason).
    """
    d = design
    b_hp = pack_power_bounds(d["hp"], d["Ns_hp"], d["Np_hp"], It_hp, T_hp, dt)
    b_he = pack_power_bounds(d["he"], d["Ns_he"], d["Np_he"], It_he, T_he, dt)
    if b_hp is None:
        return math.nan, math.nan, "hp pack has no admissible current"
    if b_he is None:
        return math.nan, math.nan, "he pack has no admissible current"
    lo = max(P_em - b_hp[1], p_dc_from_p_he(b_he[0]))
    hi = min(P_em - b_hp[0], p_dc_from_p_he(b_he[1]))
    if lo > hi:
        return (
            math.nan,
            math.nan,
            (
                f"empty admissible set: P_em = {P_em:.3f} W needs P_dc in "
                f"[{P_em - b_hp[1]:.3f}, {P_em - b_hp[0]:.3f}] (hp) but he allows "
                f"[{p_dc_from_p_he(b_he[0]):.3f}, {p_dc_from_p_he(b_he[1]):.3f}]"
            ),
        )
    return lo, hi, None


def split_currents(design, It_hp, T_hp, It_he, T_he, P_em, P_dc):
    """Everything that follows from a P_dc (vectorised in P_dc).

    Returns dict with P_hp, P_he (W), pack Voc/R, pack currents I_hp/I_he,
    cell currents Ic_hp/Ic_he.  An absent pack (Np = 0) has zero current.
    """
    d = design
    P_dc = np.asarray(P_dc, dtype=float)
    out = {"P_dc": P_dc, "P_hp": P_em - P_dc, "P_he": p_he_from_p_dc(P_dc)}
    for key, It, T in (("hp", It_hp, T_hp), ("he", It_he, T_he)):
        Ns, Np = d["Ns_" + key], d["Np_" + key]
        if Np == 0:
            out["Voc_" + key] = 0.0
            out["R_" + key] = 0.0
            out["I_" + key] = np.zeros_like(P_dc)
            out["Ic_" + key] = np.zeros_like(P_dc)
            continue
        cell = d[key]
        Voc = Ns * float(ocv(cell, It, T))
        R = Ns / Np * float(resistance(cell, It, T))
        I = current_from_power(Voc, R, out["P_" + key])
        out["Voc_" + key] = Voc
        out["R_" + key] = R
        out["I_" + key] = I
        out["Ic_" + key] = I / Np
    return out


J_Q_USD_PER_J = 0.32 / 3.6e6  # 0.32 USD/kWh, 1 kWh = 3.6e6 J


def objective_rate(design, It_hp, T_hp, It_he, T_he, P_em, P_dc, objective="energy", lam_hp=0.0):
    """Per-step objective rate as a function of P_dc (vectorised).

    energy: Voc_hp I_hp + Voc_he I_he (W, pack level)
    tco:    J_b,hp ddelta_hp/dt + J_b,he ddelta_he/dt + J_Q * energy rate (USD/s)
    lam_hp: optional constant co-state on the hp pack current (added as
            lam_hp * I_hp; 0 in the paper study).
    """
    s = split_currents(design, It_hp, T_hp, It_he, T_he, P_em, P_dc)
    energy = s["Voc_hp"] * s["I_hp"] + s["Voc_he"] * s["I_he"]
    if objective == "energy":
        rate = energy
    elif objective == "tco":
        rate = J_Q_USD_PER_J * energy
        if design["Np_hp"] > 0:
            rate = rate + design["J_b_hp"] * ddelta_dt(design["hp"], s["Ic_hp"])
        if design["Np_he"] > 0:
            rate = rate + design["J_b_he"] * ddelta_dt(design["he"], s["Ic_he"])
    else:
        raise ValueError("objective must be 'energy' or 'tco'")
    if lam_hp:
        rate = rate + lam_hp * s["I_hp"]
    return rate


def constraints_ok(design, It_hp, T_hp, It_he, T_he, P_em, P_dc, dt, tol=1e-9):
    """Direct (not closed-form) check of every §6 limit for candidate P_dc's.

    Used by the tests to validate admissible_interval.  Vectorised in P_dc.
    """
    s = split_currents(design, It_hp, T_hp, It_he, T_he, P_em, P_dc)
    ok = np.ones(np.shape(s["P_dc"]), dtype=bool)
    for key, It, T in (("hp", It_hp, T_hp), ("he", It_he, T_he)):
        if design["Np_" + key] == 0:
            ok &= np.abs(s["P_" + key]) <= tol
            continue
        c = CELLS[design[key]]
        Ic = s["Ic_" + key]
        V = terminal_voltage(c, It, T, np.nan_to_num(Ic, nan=0.0))
        It_new = It + Ic * dt / 3600.0
        ok &= np.isfinite(Ic)
        ok &= (Ic <= c["I_max"] + tol) & (Ic >= c["I_min"] - tol)
        ok &= (V <= c["V_max"] + tol) & (V >= c["V_min"] - tol)
        ok &= (It_new <= c["Q"] + tol) & (It_new >= -tol)
    return ok


def choose_p_dc(rate_of, lo, hi, n_grid=4001, rounds=4, n_local=201):
    """Brute-force argmin of rate_of(P_dc) over [lo, hi].

    Dense grid (plus P_dc = 0 if admissible, the kink), then `rounds` local
    grids of n_local points on [best - h, best + h] (h = previous spacing,
    best itself always included), clipped to [lo, hi].
    """
    if hi <= lo:
        return lo
    xs = np.linspace(lo, hi, n_grid)
    if lo < 0.0 < hi:
        xs = np.append(xs, 0.0)
    f = rate_of(xs)
    best = xs[int(np.nanargmin(f))]
    h = (hi - lo) / (n_grid - 1)
    for _ in range(rounds):
        a, b = max(lo, best - h), min(hi, best + h)
        xs = np.append(np.linspace(a, b, n_local), best)
        f = rate_of(xs)
        best = xs[int(np.nanargmin(f))]
        h = (b - a) / (n_local - 1)
    return float(best)


# ---------------------------------------------------------------------------
# §6-7 Simulation of one design
# ---------------------------------------------------------------------------


def simulate(he, hp, gamma, t, v, objective="energy", n_grid=4001, lam_hp=0.0, d_l_km=100000.0):
    """Run one design point with explicit Euler and a brute-force power split.

    Returns a dict with per-step traces (length N-1 = number of intervals,
    states length N) and every §7 output.  Infeasible designs return
    feasible=False with a reason (and, for an empty admissible set, the step
    index and time); totals then cover the steps done before the failure.
    Definitions: dSoC = SoC_final - SoC_initial (negative when discharged);
    energies in J unless the key ends in _kWh; J_E in kWh, J_TCO in USD.
    """
    d = sizing(he, hp, gamma)
    veh = vehicle_power(t, v, d["mass"])
    dt_arr, P_em_arr = veh["dt"], veh["P_em"]
    n = len(dt_arr)
    res = {
        "design": d,
        "objective": objective,
        "gamma": float(gamma),
        "mass": d["mass"],
        "Ns_hp": d["Ns_hp"],
        "Np_hp": d["Np_hp"],
        "Ns_he": d["Ns_he"],
        "Np_he": d["Np_he"],
        "vehicle": veh,
        "t": np.asarray(t, dtype=float),
    }
    if not d["power_ok"]:
        res.update(
            feasible=False, reason=d["power_reason"], fail_step=None, fail_time=None, n_steps_done=0
        )
        return res

    trace_keys = [
        "P_em",
        "P_dc",
        "P_dc_lo",
        "P_dc_hi",
        "P_hp",
        "P_he",
        "I_hp",
        "I_he",
        "Ic_hp",
        "Ic_he",
        "V_hp",
        "V_he",
        "Voc_hp",
        "Voc_he",
        "R_hp",
        "R_he",
        "rate",
    ]
    tr = {k: np.full(n, np.nan) for k in trace_keys}
    st = {
        k: np.full(n + 1, np.nan)
        for k in ("It_hp", "It_he", "T_hp", "T_he", "delta_hp", "delta_he")
    }

    cells = {"hp": CELLS[hp], "he": CELLS[he]}
    exists = {"hp": d["Np_hp"] > 0, "he": d["Np_he"] > 0}
    x = {}
    for key in ("hp", "he"):
        x["It_" + key] = 0.1 * cells[key]["Q"]  # SoC 0.9
        x["T_" + key] = T_AMB
        x["delta_" + key] = 0.0
    for k in st:
        st[k][0] = x[k]

    feasible, reason, fail_step, fail_time = True, None, None, None
    k_done = 0
    for k in range(n):
        dt, P_em = float(dt_arr[k]), float(P_em_arr[k])
        args = (x["It_hp"], x["T_hp"], x["It_he"], x["T_he"])
        lo, hi, why = admissible_interval(d, *args, P_em, dt)
        if why is not None:
            feasible, reason = False, why
            fail_step, fail_time = k, float(res["t"][k])
            reason = f"step {k} (t = {fail_time:g} s): {why}"
            break

        def rate_of(p, _a=args, _P=P_em):
            return objective_rate(d, *_a, _P, p, objective, lam_hp)

        P_dc = choose_p_dc(rate_of, lo, hi, n_grid=n_grid)
        s = split_currents(d, *args, P_em, P_dc)
        tr["P_em"][k], tr["P_dc"][k] = P_em, P_dc
        tr["P_dc_lo"][k], tr["P_dc_hi"][k] = lo, hi
        tr["rate"][k] = float(rate_of(np.array(P_dc)))
        for key in ("hp", "he"):
            I = float(s["I_" + key])
            tr["P_" + key][k] = float(s["P_" + key])
            tr["I_" + key][k] = I
            tr["Ic_" + key][k] = float(s["Ic_" + key])
            tr["Voc_" + key][k] = s["Voc_" + key]
            tr["R_" + key][k] = s["R_" + key]
            tr["V_" + key][k] = s["Voc_" + key] - s["R_" + key] * I

        # explicit Euler with the step-start states
        for key in ("hp", "he"):
            if not exists[key]:
                continue
            c, Ic = cells[key], float(s["Ic_" + key])
            It, T = x["It_" + key], x["T_" + key]
            dIt = float(dIt_dt(Ic))
            dT = float(dT_dt(c, It, T, Ic))
            dD = float(ddelta_dt(c, Ic))
            x["It_" + key] = It + dIt * dt
            x["T_" + key] = T + dT * dt
            x["delta_" + key] = x["delta_" + key] + dD * dt
        for kk in st:
            st[kk][k + 1] = x[kk]
        k_done = k + 1

    res.update(tr)
    res.update(st)
    res.update(
        feasible=feasible,
        reason=reason,
        fail_step=fail_step,
        fail_time=fail_time,
        n_steps_done=k_done,
    )

    # ---- §7 outputs over the steps done -------------------------------
    m = slice(0, k_done)
    dtm = dt_arr[m]

    def integ(y):
        return float(np.sum(np.asarray(y)[m] * dtm))

    out = {}
    for key in ("hp", "he"):
        I = tr["I_" + key]
        out["E_ec_" + key] = integ(tr["Voc_" + key] * I)  # J
        out["E_t_" + key] = integ(tr["V_" + key] * I)  # J
        out["E_loss_" + key] = integ(tr["R_" + key] * I**2)  # J
        if exists[key]:
            Q = cells[key]["Q"]
            soc = 1.0 - st["It_" + key] / Q
            out["SoC0_" + key] = float(soc[0])
            out["SoCf_" + key] = float(soc[k_done])
            out["dSoC_" + key] = float(soc[k_done] - soc[0])
            out["delta_" + key] = float(st["delta_" + key][k_done])
            out["T_peak_" + key] = float(np.max(st["T_" + key][: k_done + 1]))
        else:
            for q in ("SoC0_", "SoCf_", "dSoC_", "delta_", "T_peak_"):
                out[q + key] = math.nan if q != "delta_" else 0.0
    out["E_shaft"] = integ(veh["P_shaft"])
    out["E_em"] = integ(veh["P_em"])
    out["E_loss_em"] = integ(veh["P_loss_em"])
    out["E_loss_dc"] = integ(tr["P_he"] - tr["P_dc"])
    out["E_abs_he"] = integ(np.abs(tr["P_he"]))
    out["d_c_km"] = integ(veh["v_mean"]) / 1000.0
    out["J_E_kWh"] = (out["E_ec_hp"] + out["E_ec_he"]) / 3.6e6
    d_c = out["d_c_km"] if out["d_c_km"] > 0 else math.nan
    out["J_TCO"] = (
        d["J_b_hp"] * (d_l_km * out["delta_hp"] / d_c + 1.0)
        + d["J_b_he"] * (d_l_km * out["delta_he"] / d_c + 1.0)
        + 0.32 * out["J_E_kWh"] / d_c * d_l_km
    )
    out["eff_hp"] = _ratio(out["E_t_hp"], out["E_ec_hp"])
    out["eff_he"] = _ratio(out["E_t_he"], out["E_ec_he"])
    out["eff_dc"] = 1.0 - _ratio(out["E_loss_dc"], out["E_abs_he"])
    out["eff_em"] = _ratio(out["E_shaft"], out["E_em"])
    res.update(out)
    return res


def _ratio(a, b):
    """a / b, NaN when b == 0 (absent pack, or a run that failed at step 0)."""
    return a / b if b != 0 else math.nan


def power_feasible_gammas(he, hp, n=101):
    """gamma grid points (0, 1/(n-1), ..., 1) meeting the power constraint."""
    gs = [i / (n - 1) for i in range(n)]
    return [g for g in gs if sizing(he, hp, g)["power_ok"]]
