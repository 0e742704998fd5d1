"""Tables of the heterogeneous evaluation: markdown for people, JSON for scripts."""

from __future__ import annotations

__all__ = ["hetero_markdown", "row_difference"]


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


def row_difference(result: dict, row_a: str, row_b: str) -> dict:
    """The largest absolute difference between two rows over every metric of every agent and noise level.

    Integer entries are counts (``num_gt``, ``num_pred``), not metrics: a codec that
    drops a few low-score boxes changes ``num_pred`` by hundreds while AP moves by
    thousandths, so counts are left out.
    """
    worst, where = 0.0, "no metric"
    for sigma, block in result.items():
        for agent, metrics in block[row_a].items():
            for k, v in metrics.items():
                w = block[row_b][agent][k]
                if isinstance(v, int) and isinstance(w, int):
                    continue
                if v != v or w != w:  # NaN (e.g. AP with no ground truth): equal only if both are
                    if (v != v) != (w != w):
                        return {"max_abs_difference": float("inf"), "where": f"{sigma} {agent} {k}: {v} vs {w}"}
                    continue
                if abs(v - w) > worst or where == "no metric":
                    worst, where = max(worst, abs(v - w)), f"{sigma} {agent} {k}: {v:.4f} vs {w:.4f}"
    return {"max_abs_difference": worst, "where": where}
