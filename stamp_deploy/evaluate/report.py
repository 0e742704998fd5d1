"""Tables of the heterogeneous evaluation: markdown for people, JSON for scripts."""

from __future__ import annotations

__all__ = ["hetero_markdown", "row_difference", "block_title"]


def block_title(key: str, result: dict) -> str:
    """What a block of the result is: ``sigma=S`` a pose-noise level, ``latency=L`` a latency in milliseconds."""
    if key.startswith("latency="):
        latency = key.split("=", 1)[1]
        age = result.get("age_ms", {}).get(latency)
        return f"latency {latency} ms" + (f" (messages {age:.0f} ms old on average)" if age is not None else "")
    return f"pose noise {key.replace('sigma=', 'σ = ')}"


def hetero_markdown(result: dict, main_metrics: dict[str, str], title: str = "Heterogeneous collaboration") -> str:
    """One block per noise level (or latency); rows are settings, columns the agents' own metrics."""
    names = list(main_metrics)
    lines = [f"### {title}", ""]
    for key, block in result.items():
        if key == "age_ms":
            continue
        lines.append(f"**{block_title(key, result)}**")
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
        if sigma == "age_ms":
            continue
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
