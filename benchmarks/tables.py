"""The stdlib tables: Cells.NCA_M35A_Table and Vehicles.Model3MotorMap, and what they cost.

    python benchmarks/tables.py --write   # regenerate NCA_M35A_Table.hess, Model3MotorMap.hess
    python benchmarks/tables.py           # interpolation error, J_E, lookup cost

The points are the cell's own equations (elaborated from NCA_M35A.hess and evaluated) at
1 % SoC steps and 5 K temperature steps. Measured: the largest relative error of the tables'
Voc and R against the law between the points (the interpolation error), the paper study's
J_E with the table cell as the he cell against NCA_M35A, and the cost of a table lookup in
the compiled kernel against an exp of the same array.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hessdsl.lang import ast
from hessdsl.model.elaborate import Elaborator
from hessdsl.model.evaluate import evaluate, evaluate_parameters
from hessdsl.model.library import Library, library_roots
from hessdsl.model.tables import lookup

ROOT = Path(__file__).resolve().parents[1]
TARGET = ROOT / "models" / "HESS" / "Cells" / "NCA_M35A_Table.hess"
MOTOR = ROOT / "models" / "HESS" / "Vehicles" / "Model3MotorMap.hess"
CELL_DESCRIPTION = (
    "NCA cell Molicel INR-18650-M35A as tables: Voc and R of NCA_M35A's Tremblay/Rint law "
    "sampled at 1 % SoC steps and 5 K from {lo:.2f} K to {hi:.2f} K (benchmarks/tables.py "
    "writes this file; ratings, thermal and ageing data as NCA_M35A)")
MOTOR_DESCRIPTION = (
    "The paper's motor-inverter (Vehicles.Motor, paper-study section 3) as a loss map: its "
    "analytic loss law sampled every 50 rad/s up to 1200 rad/s and every 25 N*m from -400 to "
    "400 N*m (benchmarks/tables.py writes this file); 239 kW motoring and regenerating")
SPEED = np.arange(0.0, 1200.0 + 1e-9, 50.0)  # rad/s: 130 km/h is 970 rad/s at the motor
TORQUE = np.arange(-400.0, 400.0 + 1e-9, 25.0)  # N*m
SOC = np.round(np.linspace(0.0, 1.0, 101), 12)
TEMP = np.arange(263.15, 338.15 + 1e-9, 5.0)


def cell_law(name: str = "NCA_M35A"):
    """(Voc(SoC, T), R(SoC, T), parameters) from the cell's elaborated equations."""
    lib = Library(library_roots())
    flat = Elaborator(lib).flatten(lib.find(("HESS", "Cells", name)))
    params = {k: v for k, v in evaluate_parameters(flat, {}, 1).items() if not isinstance(v, str)}

    def law(soc, temp):
        env = dict(params)
        env["It"] = (1 - soc) * params["Q"]
        env["T"] = temp
        for _ in range(len(flat.equations)):  # explicit equations, in any order
            for eq in flat.equations:
                if isinstance(eq.lhs, ast.Ref) and eq.lhs.name[0] not in env:
                    try:
                        env[eq.lhs.name[0]] = evaluate(eq.rhs, env)
                    except KeyError:
                        continue
        return env["Voc"], env["R"]

    return law, params, flat


def table_text(law, params) -> str:
    s, t = np.meshgrid(SOC, TEMP, indexing="ij")
    voc, r = law(s, t)

    def matrix(values, unit):
        rows = [", ".join(f"{v:.9g}" for v in row) for row in values]
        return "{" + ",\n      ".join("{" + row + "}" for row in rows) + "} [" + unit + "]"

    return f'''within HESS.Cells;

import HESS.Units.*;

model NCA_M35A_Table "{CELL_DESCRIPTION.format(lo=TEMP[0], hi=TEMP[-1])}"
  extends TableCell(
    chemistry = "NCA",
    Q = 3.5 [A*h],
    V_nom = 3.6 [V], V_max = 4.2 [V], V_min = 2.5 [V],
    mass = 0.0485 [kg],
    P_max = 521 [W/kg]*mass, I_max = P_max/V_nom, I_min = -3.5 [A],
    N_cycles = 400,
    kappa = 0.05 [W/K],
    cost = 140 [USD/(kW*h)],
    soc = 0:0.01:1,
    temp = {{{", ".join(f"{x:.2f}" for x in TEMP)}}} [K],
    ocv = {matrix(voc, "V")},
    r = {matrix(r, "Ohm")});
end NCA_M35A_Table;
'''


def motor_text() -> str:
    """The paper's analytic loss law (Vehicles.Motor, paper-study section 3) on a grid."""
    lib = Library(library_roots())
    flat = Elaborator(lib).flatten(lib.find(("HESS", "Vehicles", "Motor")))
    env = {k: v for k, v in evaluate_parameters(flat, {}, 1).items() if not isinstance(v, str)}
    (eq,) = flat.equations
    env["omega"], env["tau"] = np.meshgrid(SPEED, TORQUE, indexing="ij")
    loss = evaluate(eq.rhs, env)
    rows = ",\n      ".join("{" + ", ".join(f"{v:.9g}" for v in row) + "}" for row in loss)
    return f'''within HESS.Vehicles;

import HESS.Units.*;

# timed here: no design read back as solved before by another run (solve/reuse)
os.environ["HESS_NO_RESULT_CACHE"] = "1"

model Model3MotorMap "{MOTOR_DESCRIPTION}"
  extends MapMotor(
    P_max = 239 [kW], P_regen_max = 239 [kW],
    w = 0:50:1200 [rad/s],
    tq = -400:25:400 [N*m],
    loss = {{{rows}}} [W]);
end Model3MotorMap;
'''


def interpolation_error(law) -> dict:
    """Largest relative error of the tables against the law, in the cells and at points."""
    lib = Library(library_roots())
    flat = Elaborator(lib).flatten(lib.find(("HESS", "Cells", "NCA_M35A_Table")))
    tables = {eq.lhs.name[0]: eq.rhs for eq in flat.equations
              if isinstance(eq.rhs, ast.Table)}
    out = {}
    for low in (0.0, 0.05):  # the polarisation term steepens towards empty
        s = np.linspace(low + 0.0005, 0.9995, 2000)
        t = np.linspace(TEMP[0], TEMP[-1], 151)
        s, t = np.meshgrid(s, t, indexing="ij")
        voc, r = law(s, t)
        out[low] = (float(np.max(np.abs(lookup(tables["Voc"], s, t) / voc - 1))),
                    float(np.max(np.abs(lookup(tables["R"], s, t) / r - 1))))
    return out


def paper_j_e(he: str, gamma: str) -> dict:
    text = (ROOT / "models" / "paper_study.hess").read_text()
    text = text.replace("he.cell = Cells.NCA_M35A", f"he.cell = Cells.{he}")
    text = text.replace("sweep hess.gamma in 0:0.01:1;", f"sweep hess.gamma in {gamma};")
    with tempfile.TemporaryDirectory() as tmp:
        study, out = Path(tmp) / "study.hess", Path(tmp) / "r.json"
        study.write_text(text)
        subprocess.run([sys.executable, "-m", "hessdsl.cli", "run", str(study), "--quiet",
                        "--json", str(out)], check=True)
        data = json.loads(out.read_text())
    return {(p["hp"], pt["gamma"]): pt["J_E_kWh"] for p in data["pairs"] for pt in p["points"]
            if pt["feasible"]}


def lookup_cost(n: int = 1_000_000) -> tuple[float, float]:
    """Seconds per array of n: the generated scalar table function and exp, both in numba."""
    import numba

    from hessdsl.compile.codegen import _table_source
    from hessdsl.compile.symbolic import symbol, table_function

    table = ast.Table(("interpolate",), (ast.Ref(("u",)),), grid=(tuple(map(float, SOC)),),
                      values=tuple(map(float, 3.0 + SOC**2)), extrapolation="hold")
    fn = table_function(table)(symbol("u"))
    folder = Path(tempfile.mkdtemp())  # numba caches from a file, as the kernel module does
    (folder / "lookup_module.py").write_text(
        "import numba\nimport numpy\n" + "\n".join(_table_source(fn, scalar=True)) + "\n")
    sys.path.insert(0, str(folder))
    f = getattr(__import__("lookup_module"), type(fn).__name__)

    @numba.njit
    def tabled(u):
        out = np.empty_like(u)
        for i in range(u.size):
            out[i] = f(u[i])
        return out

    @numba.njit
    def exps(u):
        out = np.empty_like(u)
        for i in range(u.size):
            out[i] = np.exp(u[i])
        return out

    u = np.cumsum(np.random.default_rng(1).normal(0, 1e-4, n)) % 1.0  # a slowly moving SoC
    tabled(u), exps(u)
    best = []
    for g in (tabled, exps):
        runs = []
        for _ in range(7):
            t0 = time.perf_counter()
            g(u)
            runs.append(time.perf_counter() - t0)
        best.append(min(runs))
    return best[0], best[1]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--write", action="store_true")
    parser.add_argument("--gamma", default="0:0.1:1")
    args = parser.parse_args()
    law, params, _ = cell_law()
    if args.write:
        TARGET.write_text(table_text(law, params))
        MOTOR.write_text(motor_text())
        print(f"wrote {TARGET} and {MOTOR}")
        return
    for low, (e_voc, e_r) in interpolation_error(law).items():
        print(f"interpolation error (max relative) for SoC in [{low}, 1]: Voc {e_voc:.2e}, "
              f"R {e_r:.2e}")
    law_je, table_je = paper_j_e("NCA_M35A", args.gamma), paper_j_e("NCA_M35A_Table", args.gamma)
    diffs = [abs(table_je[k] / law_je[k] - 1) for k in law_je if k in table_je]
    print(f"paper study, he = table cell: {len(diffs)} feasible designs in both, "
          f"max |J_E/J_E(law) - 1| = {max(diffs):.2e}; "
          f"feasible only in one: {len(set(law_je) ^ set(table_je))}")
    t_table, t_exp = lookup_cost()
    print(f"lookup in the kernel: {t_table * 1e3:.2f} ms, exp {t_exp * 1e3:.2f} ms per 1e6 "
          f"values: {t_table / t_exp:.2f}x")


if __name__ == "__main__":
    main()
