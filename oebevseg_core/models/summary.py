"""`oebevseg model-summary`: parameter counts of paper Table II's rows.

The paper's count is compared with ``comparable``: the network's parameters plus the loss's
three uncertainty weights, minus the affine parameters of our instance norms (the paper's code
uses ``nn.InstanceNorm2d`` without affine parameters; ours is a GroupNorm(c, c) with them).
"""

from __future__ import annotations

import json

from torch import nn

from oebevseg_core.models.config import TABLE_II_ROWS, preset

# Paper Table II parameter counts (millions).
PAPER_PARAMS_M = {"baseline": 62.27, "normal": 68.94, "normal+bev": 69.23, "surround": 69.69,
                  "surround+bev": 69.98, "surround+bev+pv": 80.37}
UNCERTAINTY_WEIGHTS = 3  # OEBevSegLoss.log_vars


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def instance_norm_affine(module: nn.Module) -> int:
    """Affine parameters of the instance norms (GroupNorm with one group per channel)."""
    return sum(p.numel() for m in module.modules()
               if isinstance(m, nn.GroupNorm) and m.num_groups == m.num_channels
               for p in m.parameters())


def table_ii(preset_name: str, modality: str = "c") -> list[dict]:
    from oebevseg_core.models.oebevseg import OEBevSeg

    rows = []
    for row, ebc, bev, pv in TABLE_II_ROWS:
        cfg = preset(preset_name, ebc=ebc, cioe_bev=bev, cioe_pv=pv, modality=modality)
        model = OEBevSeg(cfg)
        params, affine = count_parameters(model), instance_norm_affine(model)
        rows.append({"row": row, "ebc": ebc, "cioe_bev": bev, "cioe_pv": pv,
                     "params": params, "norm_affine": affine,
                     "comparable": params + UNCERTAINTY_WEIGHTS - affine})
    return rows


def format_table(rows: list[dict], preset_name: str) -> str:
    paper = preset_name == "paper"
    lines = [f"{'row':<18}{'ebc':<10}{'cioe_bev':<10}{'cioe_pv':<9}{'params':>10}"
             f"{'comparable':>12}" + ("     paper    diff" if paper else "")]
    for r in rows:
        line = (f"{r['row']:<18}{r['ebc']:<10}{str(r['cioe_bev']):<10}{str(r['cioe_pv']):<9}"
                f"{r['params'] / 1e6:>9.3f}M{r['comparable'] / 1e6:>11.3f}M")
        if paper:
            ref = PAPER_PARAMS_M[r["row"]]
            line += f"  {ref:>7.2f}M  {r['comparable'] / 1e6 - ref:+.3f}M"
        lines.append(line)
    lines.append("comparable = params + 3 uncertainty weights - instance-norm affine parameters "
                 "(the paper's code has none)")
    return "\n".join(lines)


def to_json(rows: list[dict]) -> str:
    return json.dumps(rows, indent=1)
