"""How the report names parameters and numbers: labels with units, nm and um strings."""

from __future__ import annotations

__all__ = ["PARAM_LABELS", "label", "nm", "um"]

#: how a parameter is named in the report's tables, with its unit
PARAM_LABELS = {
    "M_kg": ("M", "kg"), "D_Ns_per_m": ("D", "N s/m"), "K_N_per_m": ("K", "N/m"),
    "T_N_per_V": ("T", "N/V"), "a1_per_m": ("a1", "1/m"), "a2_per_m2": ("a2", "1/m^2"),
    "b1_N_per_m": ("b1", "N/m"), "b0_N": ("b0", "N"),
}

def label(name: str) -> str:
    sym, unit = PARAM_LABELS.get(name, (name, ""))
    return f"{sym} ({unit})" if unit else sym


def um(v):
    return "-" if v is None else f"{1e6 * v:.4g}"


def nm(v):
    return "-" if v is None else f"{1e9 * v:.4g}"
