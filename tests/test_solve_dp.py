"""Dynamic programming over the hp pack's SoC (hessdsl.solve.dp), a global reference for PMP.

- free end, DP is a global method: its J_E is at most PMP λ = 0's plus the interpolation error
  of its cost-to-go; charge-sustaining, PMP (constant λ) is within 0.5 % of DP;
- every step of a DP trajectory respects every limit, and the trajectory closes the energy
  balance of each pack and of the bus;
- refining the grid does not raise J_E by more than the interpolation error;
- on a tiny case (4 steps, 7 grid points, controls that land on grid points) the DP equals an
  exhaustive enumeration of all control sequences, evaluated with the compiled functions;
- the rollout books a given control sequence exactly like the PMP kernel, and
  `hess run --method dp --json` writes the same contract as the PMP run.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

import hessdsl
from hessdsl.cli import main
from hessdsl.results.store import KWH
from hessdsl.solve import dp
from hessdsl.solve.designs import subset
from hessdsl.solve.dp_model import Model
from hessdsl.solve.dp_passes import Options, backward, rollout
from hessdsl.solve.pmp import Drive, drive_for, simulate
from hessdsl.solve.sustaining import CS_TOLERANCE

HERE = Path(__file__).parent
STUDIES = HERE / "data" / "solve" / "studies.hess"
SHORT = HERE / "data" / "short_study.hess"


def _by_design(results):
    return {(p.pair, p.gamma): p for p in results.points}


@pytest.fixture(scope="module")
def pairs():
    """First 300 s of WLTC low, three pairs at γ = 0.3 and 0.5: PMP and DP, both objectives."""
    study = hessdsl.load(STUDIES, study_name="PairsStudy", gamma=[0.3, 0.5])
    out = {"study": study}
    for objective in ("energy", "energy_cs"):
        out[("pmp", objective)] = study.run(objective)
        out[("dp", objective)] = dp.solve_dp(study, None, objective, keep_traces=True)
    return out


@pytest.fixture(scope="module")
def harsh():
    """US06 at double speed: the current and voltage limits bind (feasible hybrid designs)."""
    study = hessdsl.load(STUDIES, study_name="HarshStudy", gamma=[0.3, 0.77])
    return {"study": study, **{objective: dp.solve_dp(study, None, objective, keep_traces=True)
                               for objective in ("energy", "energy_cs")}}


def test_dp_returns_the_run_contract(pairs):
    pmp, ours = pairs[("pmp", "energy")], pairs[("dp", "energy")]
    assert ours.objective.name == "energy" and ours.cycle == pmp.cycle
    assert [(p.pair, p.gamma) for p in ours.points] == [(p.pair, p.gamma) for p in pmp.points]
    assert all(p.feasible for p in ours.points)
    assert set(ours.points[0].metrics) == set(pmp.points[0].metrics)
    assert ours.to_json("x")["pairs"][0].keys() == pmp.to_json("x")["pairs"][0].keys()


def test_free_end_dp_is_not_worse_than_pmp(pairs):
    """DP searches every hp SoC path; PMP λ = 0 is one of them. The tolerance is the DP's own
    interpolation error: the gap between its cost-to-go at the start and the J_E its
    controls realise (linear interpolation of a convex cost-to-go between grid points)."""
    pmp = _by_design(pairs[("pmp", "energy")])
    compared = 0
    for p in pairs[("dp", "energy")].points:
        q = pmp[(p.pair, p.gamma)]
        j_dp, j_pmp = p.metrics["J_E_kWh"], q.metrics["J_E_kWh"]
        interpolation = abs(p.extra["dp_value_kWh"] - j_dp)
        assert interpolation < 1e-3 * j_dp, (p.pair, p.gamma, interpolation)
        assert j_dp <= j_pmp + interpolation + 1e-9 * j_pmp, (p.pair, p.gamma, j_dp, j_pmp)
        assert abs(j_dp - j_pmp) < 1e-3 * j_pmp  # on this cycle the free end changes little
        compared += 1
    assert compared == 6


def test_charge_sustaining_pmp_within_half_a_percent_of_dp(pairs):
    pmp = _by_design(pairs[("pmp", "energy_cs")])
    free = _by_design(pairs[("dp", "energy")])
    for p in pairs[("dp", "energy_cs")].points:
        q = pmp[(p.pair, p.gamma)]
        assert p.feasible and q.feasible, (p.reason, q.reason)
        assert abs(p.metrics["dSoC_hp"]) <= CS_TOLERANCE
        j_dp, j_pmp = p.metrics["J_E_kWh"], q.metrics["J_E_kWh"]
        assert abs(j_pmp - j_dp) <= 5e-3 * j_dp, (p.pair, p.gamma, j_pmp, j_dp)
        # ending where it started costs energy: above the free-end optimum
        assert j_dp > free[(p.pair, p.gamma)].metrics["J_E_kWh"]


def _limits(group, d):
    P = f"{group.roles['topology']}."

    def par(name):
        return float(np.atleast_1d(group.params[P + name])[d if np.ndim(group.params[P + name])
                                                            else 0])

    return par


@pytest.mark.parametrize("objective", ["energy", "energy_cs"])
@pytest.mark.parametrize("case", ["pairs", "harsh"])
def test_every_step_respects_every_limit(pairs, harsh, case, objective):
    runs = pairs if case == "pairs" else harsh
    results = runs[("dp", objective)] if case == "pairs" else runs[objective]
    groups = runs["study"].compiled.groups
    dt = np.asarray(runs["study"].cycle.intervals.dt)
    checked = binding = 0
    for p in results.points:
        if not p.feasible:
            continue
        tr = results.trace(p)
        par = _limits(groups[p.group], p.index)
        assert np.all(tr["P_dc"] >= tr["P_dc_min"] - 1e-6 * (1 + abs(tr["P_dc_min"])))
        assert np.all(tr["P_dc"] <= tr["P_dc_max"] + 1e-6 * (1 + abs(tr["P_dc_max"])))
        for b in ("hp", "he"):
            Ns, Np = par(f"{b}.Ns"), par(f"{b}.Np")
            cell_i, cell_v = tr[f"I_{b}"] / Np, tr[f"V_{b}"] / Ns
            lo_i, hi_i = par(f"{b}.cell.I_min"), par(f"{b}.cell.I_max")
            lo_v, hi_v = par(f"{b}.cell.V_min"), par(f"{b}.cell.V_max")
            assert np.all(cell_i >= lo_i * (1 + 1e-6)) and np.all(cell_i <= hi_i * (1 + 1e-6))
            assert np.all(cell_v >= lo_v * (1 - 1e-6)) and np.all(cell_v <= hi_v * (1 + 1e-6))
            # SoC after every step (the trace holds the step's start, the last one is final)
            soc_after = np.append(tr[f"SoC_{b}"][1:], tr[f"SoC_{b}"][0] + p.metrics[f"dSoC_{b}"])
            assert np.all(soc_after >= -1e-9) and np.all(soc_after <= 1 + 1e-9)
            binding += int(np.any(np.isclose(cell_i, lo_i, rtol=1e-5)) or
                           np.any(np.isclose(cell_i, hi_i, rtol=1e-5)) or
                           np.any(np.isclose(cell_v, hi_v, rtol=1e-5)))
        assert len(tr["P_dc"]) == len(dt)
        checked += 1
    assert checked >= 4
    if case == "harsh":
        assert binding > 0  # the limits are active, not just far away


@pytest.mark.parametrize("objective", ["energy", "energy_cs"])
def test_dp_trajectory_closes_the_energy_balance(pairs, objective):
    results = pairs[("dp", objective)]
    groups = pairs["study"].compiled.groups
    dt = np.asarray(pairs["study"].cycle.intervals.dt)
    for p in results.points:
        m, tr = p.metrics, results.trace(p)
        par = _limits(groups[p.group], p.index)
        for b in ("hp", "he"):
            # per pack: electrochemical = terminal + Joule loss, loss >= 0
            assert m[f"E_ec_{b}_kWh"] == pytest.approx(m[f"E_t_{b}_kWh"] + m[f"E_loss_{b}_kWh"],
                                                       rel=1e-12, abs=1e-12)
            assert m[f"E_loss_{b}_kWh"] >= 0  # 0 for a pack left idle (free end, short cycle)
            # the totals are the integrals of the traces
            e_t = np.sum(tr[f"V_{b}"] * tr[f"I_{b}"] * dt) / KWH
            assert e_t == pytest.approx(m[f"E_t_{b}_kWh"], rel=1e-9)
            # charge balance: ΔSoC = -∫ I_cell dt / Q
            dsoc = -np.sum(tr[f"I_{b}"] / par(f"{b}.Np") * dt) / par(f"{b}.cell.Q")
            assert dsoc == pytest.approx(m[f"dSoC_{b}"], rel=1e-9, abs=1e-12)
        assert m["E_loss_hp_kWh"] + m["E_loss_he_kWh"] > 0
        # bus: hp terminals + he terminals - converter loss = motor demand
        bus = m["E_t_hp_kWh"] + m["E_t_he_kWh"] - m["E_loss_dc_kWh"]
        assert bus == pytest.approx(m["E_em_kWh"], rel=1e-9, abs=1e-12)
        assert np.allclose(tr["P_hp"] + tr["P_dc"], tr["P_em"], rtol=1e-9, atol=1e-6)


def test_refining_the_grid_lowers_j_e_within_the_interpolation_error(pairs):
    study = pairs["study"]
    coarse = dp.solve_dp(study, [0.3], "energy_cs", grid=201)
    fine = dp.solve_dp(study, [0.3], "energy_cs", grid=401)
    for c, f in zip(coarse.points, fine.points, strict=True):
        assert c.feasible and f.feasible
        j_c, j_f = c.metrics["J_E_kWh"], f.metrics["J_E_kWh"]
        err_c = abs(c.extra["dp_value_kWh"] - j_c)  # interpolation error of the coarse grid
        err_f = abs(f.extra["dp_value_kWh"] - j_f)
        assert err_f < err_c  # the cost-to-go converges ...
        assert j_f <= j_c + err_c, (c.pair, j_f, j_c, err_c)  # ... and so does J_E
        assert abs(j_f - j_c) < 5e-4 * j_c


def _tiny_problem(steps=4, k0=30):
    """One design (NMC, γ = 0.3), 4 steps of the WLTC low phase from its start states."""
    study = hessdsl.load(STUDIES, study_name="PairsStudy", gamma=[0.3])
    batch = study.batches()[0].group
    part = subset(batch, np.array([0]))
    full = drive_for(part, study.cycle.intervals, study.cycle.samples.distance_m,
                     every_output=True)
    sl = slice(k0, k0 + steps)
    drive = Drive(full.dt[sl], full.t0[sl], full.v_mean[sl], full.P_em[sl], full.P_shaft[sl],
                  full.P_loss_em[sl], full.distance_m)
    model = Model(part, drive, "energy")
    pmp = simulate(part, drive, "energy", keep_traces=True)
    _, aux, _, _ = rollout(model, lambda k, env, lo, hi: pmp.traces["P_dc"][k],
                           keep_traces=False, replay=True)
    return part, drive, model, aux


def test_dp_equals_exhaustive_enumeration_on_a_tiny_case():
    part, drive, model, aux = _tiny_problem()
    N, G, h = len(drive.dt), 7, 2e-4
    soc0 = float(np.ravel(model.env(0, model.states_at(aux, 0))[model.soc_name])[0])
    a = np.full((N + 1, 1), soc0 - h * (G // 2))
    b = np.full((N + 1, 1), soc0 + h * (G // 2))
    V, flo, fhi = backward(model, aux, a, b, Options(grid=G, landing_only=True))
    nodes = a[0, 0] + h * np.arange(G)
    start = G // 2

    # the enumeration: every control that moves the hp SoC from grid point i to grid point j
    # (found by root finding on the compiled SoC-after-step value, not by the DP's inverse),
    # its admissibility from every compiled limited variable, its cost dt·P_ec
    fn, args, outs = part.functions, part.split["args"], part.split["outputs"]
    cons = part.split["constraints"]
    soc_name = outs["values"][model.i_soc]
    lim = model.lim[:, :, 0]
    cost = np.full((N, G, G), np.inf)
    for k in range(N):
        for i in range(G):
            env = model.env(k, model.states_at(aux, k, np.array([[nodes[i]]])))
            e = {n: np.asarray(v).ravel()[0] if np.ndim(v) else v for n, v in env.items()}

            def values(u, e=e):
                e.update({c["control"]: u for c in cons})
                return dict(zip(outs["values"], fn["values"](*[e[x] for x in args["values"]]),
                                strict=True))

            for j in range(G):
                f = lambda u, j=j: values(u)[soc_name] - nodes[j]  # noqa: E731
                grid = np.linspace(-150e3, 150e3, 301)
                fg = np.array([f(u) for u in grid])
                ok = np.flatnonzero(np.isfinite(fg[:-1]) & np.isfinite(fg[1:]) &
                                    (np.sign(fg[:-1]) != np.sign(fg[1:])))
                if ok.size == 0:
                    continue
                u = brentq(f, grid[ok[0]], grid[ok[0] + 1], xtol=1e-10, rtol=1e-14)
                y = values(u)
                admissible = all(
                    lim[n, 0] - 1e-7 * (1 + abs(lim[n, 0])) <= y[outs["values"][n]]
                    <= lim[n, 1] + 1e-7 * (1 + abs(lim[n, 1]))
                    for n in range(len(cons)) if np.isfinite(y[outs["values"][n]]))
                e[model.control] = u
                rate = fn["rate_energy"](*[0.0 if x == "lam" else e[x]
                                           for x in args["rate_energy"]])[0]
                if admissible and np.isfinite(rate):
                    cost[k, i, j] = rate * drive.dt[k]
    assert np.isfinite(cost).sum() > N * G  # the case has choices at every step
    best, best_path = np.inf, None
    for path in itertools.product(range(G), repeat=N):
        total, i = 0.0, start
        for k, j in enumerate(path):
            total += cost[k, i, j]
            i = j
        if total < best:
            best, best_path = total, path
    assert np.isfinite(best)
    assert V[0, 0, start] == pytest.approx(best, rel=1e-9)
    # and the DP's cost-to-go at every grid point and step is the enumeration's from there
    for k in range(N):
        for i in range(G):
            tail = min(sum(cost[k + n, ([i] + list(p))[n], p[n]] for n in range(N - k))
                       for p in itertools.product(range(G), repeat=N - k))
            assert V[k, 0, i] == pytest.approx(tail, rel=1e-9) or (
                np.isinf(tail) and np.isinf(V[k, 0, i]))
    assert best_path != (start,) * N  # the optimum moves the hp SoC: the test is not trivial


def test_rollout_books_like_the_pmp_kernel():
    """The DP's forward pass reuses the forward model: replaying PMP's controls through it
    reproduces PMP's totals (J_E is computed the same way on both paths)."""
    study = hessdsl.load(STUDIES, study_name="PairsStudy", gamma=[0.3, 0.5])
    batch = study.batches()[0].group
    drive = drive_for(batch, study.cycle.intervals, study.cycle.samples.distance_m)
    pmp = simulate(batch, drive, "energy", keep_traces=True)
    model = Model(batch, drive, "energy")
    tot, _, tr, fail = rollout(model, lambda k, env, lo, hi: pmp.traces["P_dc"][k])
    assert fail == [None] * batch.n
    for key in ("J_energy", "E_ec_hp", "E_ec_he", "E_t_hp", "E_t_he", "E_loss_dcdc", "SoC_hp",
                "SoC_he", "delta_hp", "T_peak_he"):
        assert np.allclose(tot[key], pmp.totals[key], rtol=1e-9, atol=1e-12), key
    # and the admissible interval is the kernel's
    assert np.allclose(tr["P_dc_min"], pmp.traces["P_dc_min"], rtol=1e-7, atol=1e-3)
    assert np.allclose(tr["P_dc_max"], pmp.traces["P_dc_max"], rtol=1e-7, atol=1e-3)


def test_cli_run_method_dp_writes_the_json_contract(tmp_path, capsys):
    pmp_json, dp_json = tmp_path / "pmp.json", tmp_path / "dp.json"
    assert main(["run", str(SHORT), "--gamma", "0.5", "--quiet", "--json", str(pmp_json)]) == 0
    assert main(["run", str(SHORT), "--gamma", "0.5", "--method", "dp",
                 "--json", str(dp_json)]) == 0
    assert "J_E kWh" in capsys.readouterr().out
    a, b = json.loads(pmp_json.read_text()), json.loads(dp_json.read_text())
    assert a.keys() == b.keys() and len(a["pairs"]) == len(b["pairs"]) == 2
    for pa, pb in zip(a["pairs"], b["pairs"], strict=True):
        assert pa.keys() == pb.keys() and pa["points"][0].keys() == pb["points"][0].keys()
        assert pb["optimum"]["J_E_kWh"] <= pa["optimum"]["J_E_kWh"] * (1 + 1e-4)
    assert main(["run", str(SHORT), "--gamma", "0.5", "--method", "dp",
                 "--objective", "tco"]) == 1
    assert "dynamic programming solves" in capsys.readouterr().err
