"""`oebevseg model-summary`: parameter counts of paper Table II's rows."""

from __future__ import annotations

import json

from oebevseg_core.models.config import TABLE_II_ROWS, preset

# Paper Table II parameter counts (millions).
PAPER_PARAMS_M = {"baseline": 62.27, "normal": 68.94, "normal+bev": 69.23, "surround": 69.69,
                  "surround+bev": 69.98, "surround+bev+pv": 80.37}


def count_parameters(module) -> int:
    return sum(p.numel() for p in module.parameters())


def table_ii(preset_name: str, modality: str = "c") -> list[dict]:
    from oebevseg_core.models.oebevseg import OEBevSeg

    rows = []
    for row, ebc, bev, pv in TABLE_II_ROWS:
        cfg = preset(preset_name, ebc=ebc, cioe_bev=bev, cioe_pv=pv, modality=modality)
        rows.append({"row": row, "ebc": ebc, "cioe_bev": bev, "cioe_pv": pv,
                     "params": count_parameters(OEBevSeg(cfg))})
    return rows


def format_table(rows: list[dict], preset_name: str) -> str:
    lines = [f"{'row':<18}{'ebc':<10}{'cioe_bev':<10}{'cioe_pv':<9}{'params':>12}"
             + ("   paper    diff" if preset_name == "paper" else "")]
    for r in rows:
        line = (f"{r['row']:<18}{r['ebc']:<10}{str(r['cioe_bev']):<10}{str(r['cioe_pv']):<9}"
                f"{r['params'] / 1e6:>11.2f}M")
        if preset_name == "paper":
            ref = PAPER_PARAMS_M[r["row"]]
            line += f"  {ref:>6.2f}M  {100 * (r['params'] / 1e6 - ref) / ref:+5.1f}%"
        lines.append(line)
    return "\n".join(lines)


def to_json(rows: list[dict]) -> str:
    return json.dumps(rows, indent=1)
