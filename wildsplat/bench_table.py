"""The Markdown table of ``wildsplat bench`` (``bench.md``): per dataset, a row per view count and
method, and for ``auto`` whether it is within ``AUTO_MARGIN`` of the best method's ATE.
"""

from __future__ import annotations

from typing import Any

AUTO_MARGIN = 0.2
"""``auto`` is within this fraction of the best method's ATE, or the table says why not."""


def _check_cell(check: dict[str, Any] | None) -> str:
    if not check:
        return "-"
    if check["passed"]:
        return "pass" if check.get("conclusive", True) else "pass, not conclusive"
    return _short(f"{'fail' if check.get('judged', True) else 'not judged'}: {check['reason']}", 100)


def _fmt(value: float | None, spec: str, suffix: str = "") -> str:
    return "-" if value is None else f"{value:{spec}}{suffix}"


def _short(text: str, limit: int = 160) -> str:
    """A table cell's text: one line, at most ``limit`` characters (bench.json keeps it whole)."""
    text = " ".join(text.split()).replace("|", "/")
    return text if len(text) <= limit else text[: limit - 3].rstrip() + "..."


def best_of(rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The method with the lowest ATE among those (not auto) that registered the most images."""
    scored = [r for r in rows if r["method"] != "auto" and r["ate_pct"] is not None and r["registered"]]
    if not scored:
        return None
    most = max(r["registered"] for r in scored)
    return min((r for r in scored if r["registered"] == most), key=lambda r: r["ate_pct"])


def auto_verdict(auto: dict[str, Any], best: dict[str, Any] | None) -> str:
    """Whether ``auto`` is within AUTO_MARGIN of the best method's ATE, and why not when it is not."""
    if best is None:
        return "no other method has an ATE"
    if auto["ate_pct"] is None:
        return f"no ATE ({auto['error'] or 'no model'}); best {best['method']} {best['ate_pct']:.3g}%"
    ratio = auto["ate_pct"] / best["ate_pct"] if best["ate_pct"] > 0 else float("inf")
    within = auto["ate_pct"] <= (1 + AUTO_MARGIN) * best["ate_pct"]
    if within:
        return f"within {100 * AUTO_MARGIN:.0f}% of the best ({best['method']} {best['ate_pct']:.3g}%)"
    short = (auto["registered"] or 0) < best["registered"]
    fewer = f", and registers {auto['registered']} against {best['registered']}" if short else ""
    return f"{ratio:.2g}x the best ({best['method']} {best['ate_pct']:.3g}%){fewer}; kept because: {auto['why']}"


def markdown(report: dict[str, Any]) -> str:
    """bench.json as Markdown: the machine, commit and command, then one table per dataset."""
    m = report["machine"]
    lines = [
        f"`{report['command']}`",
        "",
        f"Commit {report['commit'] or 'unknown (not a git checkout)'}, {report['date']}; {m['cpu']}, {m['cores']} cores, "
        f"{m['memory_gb']:g} GB; last stage: {report['config']['until']}, --timeout {report['config']['timeout']:g} s.",
    ]
    train = report["config"]["until"] == "train"
    by_dataset: dict[str, list[dict[str, Any]]] = {}
    for r in report["cases"]:
        by_dataset.setdefault(r["dataset"], []).append(r)
    for name, rows in by_dataset.items():
        lines += ["", f"**{name}** ({rows[0]['of']} images; reference: {rows[0]['reference']})", ""]
        head = [
            "views",
            "method",
            "registered",
            "pose check",
            "ATE (% diam.)",
            "rotation (deg)",
            "dense points",
            "cameras / dense / all (s)",
            "peak (GB)",
            *(["PSNR / SSIM"] if train else []),
            "note",
        ]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for views in sorted({r["views"] for r in rows}):
            group = [r for r in rows if r["views"] == views]
            best = best_of(group)
            for r in group:
                check = r["check"]
                verdict = _check_cell(check)
                stages = r["stages"]
                dense = stages.get("dense", stages.get("hybrid"))
                times = f"{_fmt(stages.get('cameras'), '.0f')} / {_fmt(dense, '.0f')} / {r['seconds']:.0f}"
                method = r["method"]
                if method == "auto":
                    method = "auto: none kept" if r["error"] or not r["kept"] else f"auto: {r['kept']}"
                note = _short(r["error"] or (f"no ATE: {r['no_ate']}" if r.get("no_ate") else ""))
                if r["method"] == "auto":
                    note = "; ".join(filter(None, [auto_verdict(r, best), note]))
                cells = [
                    f"{views} of {r['of']}" if views < r["of"] else f"all {views}",
                    method,
                    "-" if r["registered"] is None else f"{r['registered']}/{views}",
                    verdict,
                    _fmt(r["ate_pct"], ".3g"),
                    _fmt(r["rotation_deg"], ".3g"),
                    _fmt(r["dense_points"], ","),
                    times,
                    _fmt(r["peak_gb"], ".2f"),
                    *([f"{_fmt(r['psnr'], '.2f')} / {_fmt(r['ssim'], '.3f')}"] if train else []),
                    note,
                ]
                lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
