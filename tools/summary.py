"""Run summaries: the JSON object every command writes and the table it prints.

One function builds the summary for both transports, so `simulate`, `up --transport local`
and `up --transport zenoh` answer with the same keys.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from skycell.hub.run_summary import METRIC_KEYS  # what every run's figures are named

# What every `up` summary holds, on either transport (the JSON contract of --summary-json).
UP_SUMMARY_KEYS = (
    *METRIC_KEYS,
    "overhead_payload_bits",
    "overhead_wire_bits",
    "steps",
    "steps_per_second",
    "agents",
    "method",
    "missed_actions",
    "missed_telemetry",
)


def mean_ci95(values: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of its 95% confidence interval (normal approximation; with
    fewer than 2 values the interval is 0)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    if x.size < 2:
        return float(x.mean()), 0.0
    return float(x.mean()), float(1.96 * x.std(ddof=1) / math.sqrt(x.size))


def write_json(path: str | Path | None, summary: Mapping[str, Any]) -> None:
    if path is None:
        return
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(summary, indent=2, sort_keys=True, default=_plain) + "\n")


def _plain(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def format_table(summary: Mapping[str, Any], title: str) -> str:
    """A readable block for the terminal: the metrics first, then counters."""
    rows = [
        ("energy efficiency", "energy_efficiency_bits_per_joule", "{:,.0f} bit/J"),
        ("coverage", "coverage_pct", "{:.2f} %"),
        ("total energy", "total_energy_j", "{:,.0f} J"),
        ("fairness (users)", "fairness_users", "{:.4f}"),
        ("fairness (load)", "fairness_load", "{:.4f}"),
        ("UAV deaths", "deaths", "{:.0f}"),
        ("overhead payload", "overhead_payload_bits", "{:,.0f} bit"),
        ("overhead on wire", "overhead_wire_bits", "{:,.0f} bit"),
        ("overhead / UAV / step", "overhead_bits_per_uav_step", "{:,.1f} bit"),
        ("  on wire / UAV / step", "overhead_wire_bits_per_uav_step", "{:,.1f} bit"),
        ("  + security on wire", "overhead_security_bits", "{:,.0f} bit"),  # Zenoh, secure
        ("paper bound / UAV / step", "paper_bound_bits_per_uav_step", "{:,.1f} bit"),
        ("missed actions", "missed_actions", "{:.0f}"),
        ("missed telemetry", "missed_telemetry", "{:.0f}"),
        ("rejected messages", "rejected_messages", "{:.0f}"),
        ("steps", "steps", "{:.0f}"),
        ("steps / s", "steps_per_second", "{:,.1f}"),
    ]
    lines = [title]
    for label, key, fmt in rows:
        if key not in summary:
            continue
        value = summary[key]
        ci = summary.get(f"{key}_ci95")
        text = fmt.format(value)
        if ci:
            text += f"  (± {fmt.format(ci).split(' ')[0]})"
        lines.append(f"  {label:<26} {text}")
    lines += _marks(summary)
    return "\n".join(lines)


def _marks(summary: Mapping[str, Any]) -> list[str]:
    """What makes a Zenoh run's figures less than whole, said under the table: no security,
    a run stopped early, a member's figures left out (docs/ZENOH.md, "Security")."""
    out = []
    if summary.get("security") == "off":
        out.append(f"  {'security':<26} OFF (--insecure: no TLS, no access control)")
    if summary.get("interrupted"):
        out.append(f"  INTERRUPTED: {summary['interrupted']}")
    for e in summary.get("reports_lost") or ():
        out.append(f"  INCOMPLETE: agent {e.get('agent')}: its final report never came")
    for e in summary.get("reports_flagged") or ():
        out.append(
            f"  INCOMPLETE: agent {e.get('agent')}: {e.get('field')} refused "
            f"({e.get('reason')}), {e.get('left_out')} left out of the totals"
        )
    return out
