"""The energy balance a correct solver closes on every feasible design (topologies.md)."""

from __future__ import annotations

import pytest

from hessdsl.results.store import efficiencies


def assert_energy_balance(p) -> None:
    """Per store, electrochemical = terminal + internal loss; on the bus, what the stores
    deliver is the motor's demand plus the converters' losses; J_E is the integral of the
    model's energy rate, the stores' electrochemical energy; every throughput efficiency is
    physical (None where the store moved no energy)."""
    m, stores = p.metrics, p.store_names
    for s in stores:
        assert m[f"E_ec_{s}_kWh"] == pytest.approx(m[f"E_t_{s}_kWh"] + m[f"E_loss_{s}_kWh"],
                                                   rel=1e-6, abs=1e-9)
    assert sum(m[f"E_t_{s}_kWh"] for s in stores) == pytest.approx(
        m["E_em_kWh"] + m["E_loss_dc_kWh"], rel=1e-6, abs=1e-9)
    assert m["J_E_kWh"] == pytest.approx(sum(m[f"E_ec_{s}_kWh"] for s in stores),
                                         rel=1e-9, abs=1e-12)
    eff = efficiencies(p)
    for s in stores:
        assert eff[f"eff_through_{s}"] is None or 0.9 < eff[f"eff_through_{s}"] <= 1.0
