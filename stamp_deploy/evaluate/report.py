"""Tables of the heterogeneous evaluation: markdown for people, JSON for scripts."""

from __future__ import annotations

__all__ = ["hetero_markdown"]


def hetero_markdown(result: dict, main_metrics: dict[str, str], title: str = "Heterogeneous collaboration") -> str:
    """One block per noise level; rows are settings, columns the agents' own metrics."""
    names = list(main_metrics)
    lines = [f"### {title}", ""]
    for sigma, block in result.items():
        lines.append(f"**pose noise {sigma.replace('sigma=', 'σ = ')}**")
        lines.append("")
        lines.append("| setting | " + " | ".join(f"{n} ({main_metrics[n]})" for n in names) + " |")
        lines.append("|---|" + "---:|" * len(names))
        for setting, per_agent in block.items():
            lines.append(f"| {setting} | " + " | ".join(f"{per_agent[n][main_metrics[n]]:.3f}" for n in names) + " |")
        lines.append("")
    return "\n".join(lines)
