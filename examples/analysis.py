"""From a sweep to a data frame: the energy-and-cells study (two high-power cells, two installed
energies, nine energy shares) as one pandas row per design, a pivot of the objective, and a plot.

    pip install 'hessdsl[frames]'
    python examples/analysis.py [OUT_DIR]

Writes OUT_DIR/designs.parquet (the table, readable by any Arrow tool) and
OUT_DIR/energy_vs_gamma.png; prints the pivot and the best design of each combination.
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no window
import matplotlib.pyplot as plt  # noqa: E402

import hessdsl  # noqa: E402

HERE = Path(__file__).resolve().parent


def main(out_dir: Path, study: Path = HERE / "energy_and_cells.hess") -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    results = hessdsl.load(study).run()
    designs = results.to_pandas()
    designs.to_parquet(out_dir / "designs.parquet")

    # the objective over γ: a column per cell pair and installed energy
    feasible = designs[designs["feasible"]]
    pivot = feasible.pivot_table(index="gamma", columns=["hp", "sweep"], values="J_E_kWh")
    print("electrochemical energy J_E [kWh] of the feasible designs")
    print(pivot.round(3).to_string())

    best = designs[designs["optimum"]][["hp", "sweep", "gamma", "J_E_kWh", "mass_cells_kg"]]
    print("\nthe best design of each combination")
    print(best.to_string(index=False))

    fig, ax = plt.subplots(figsize=(7, 4))
    for (hp, energy), column in pivot.items():
        ax.plot(column.index, column.values, marker="o", label=f"{hp}, {energy}")
    ax.set_xlabel("energy share γ of the high-power pack")
    ax.set_ylabel("J_E [kWh]")
    ax.set_title(f"{results.study}: {results.cycle['name']} x{results.cycle['repeat']}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / "energy_vs_gamma.png", dpi=120)
    print(f"\nwrote {out_dir / 'designs.parquet'} and {out_dir / 'energy_vs_gamma.png'}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("analysis_out"))
