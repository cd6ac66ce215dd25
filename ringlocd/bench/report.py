"""Readable text for the benches' results (``--json`` prints the raw dict instead)."""

from __future__ import annotations

from typing import Any

from ringlocd.pipeline import METHODS


def _f(v: float | None, fmt: str = ".3f") -> str:
    return "-" if v is None else format(v, fmt)


def _condition_rows(results: list[dict[str, Any]]) -> list[str]:
    head = (
        f"{'condition':<48} {'method':<11} {'found':>7} {'FP':>3} {'fail':>4} "
        f"{'σx':>6} {'σy':>6} {'σz':>6} {'dev':>6} {'err':>6} {'p95':>6} {'max':>6} "
        f"{'n°p95':>6}"
    )
    rows = [head, "-" * len(head)]
    for r in results:
        for m in METHODS:
            o = r["methods"][m]
            tracks = [t for t in o["tracks"] if t["sigma_mm"] is not None]
            sig = [max(t["sigma_mm"][k] for t in tracks) if tracks else None for k in range(3)]
            dev = max(t["mean_dev_mm"] for t in tracks) if tracks else None
            fails = sum(t["failures"] for t in o["tracks"])
            errs = sorted(o["errors_mm"])
            nerr = sorted(o["normal_errors_deg"])
            p95 = errs[min(len(errs) - 1, int(0.95 * len(errs)))] if errs else None
            np95 = nerr[min(len(nerr) - 1, int(0.95 * len(nerr)))] if nerr else None
            mean = sum(errs) / len(errs) if errs else None
            name = r["condition"]["name"] if m == METHODS[0] else ""
            rows.append(
                f"{name:<48} {m:<11} {o['detected']:>3}/{o['truth_instances']:<3} "
                f"{o['false_positives']:>3} {fails:>4} {_f(sig[0]):>6} {_f(sig[1]):>6} "
                f"{_f(sig[2]):>6} {_f(dev):>6} {_f(mean):>6} {_f(p95):>6} "
                f"{_f(errs[-1] if errs else None):>6} {_f(np95, '.2f'):>6}"
            )
    return rows


def _check(ok: bool | None) -> str:
    return "  " if ok is None else ("ok" if ok else "NO")


def accuracy_text(report: dict[str, Any]) -> str:
    """Per-condition rows for both methods, then the pooled figures against the targets."""
    lines = [
        f"bench accuracy ({report.get('detector', '?')} detector): "
        f"{report['frames_per_scene']} captures per scene; per condition "
        "the worst ring's σ and mean deviation from the mean (the paper's metric), error "
        "against truth (mm), normal error p95 (deg)",
        "",
    ]
    lines += _condition_rows(report["conditions"])
    s = report["summary"]
    lines += ["", "summary (pooled)".ljust(40) + f"{'refined':>14} {'traditional':>14}  target"]
    lines += _precision_rows(s["targets (tilt <= 35)"])
    lines += _recall_rows(s)
    if report.get("plots"):
        lines += ["", "plots: " + ", ".join(report["plots"])]
    return "\n".join(lines)


def _row(label: str, a: str, b: str, target: str, ok: bool | None) -> str:
    return f"  {label:<38}{a:>14} {b:>14}  {target} {_check(ok)}"


def _precision_rows(t: dict[str, Any]) -> list[str]:
    """σ per axis, the mean deviation from the mean and the error against truth (tilt <= 35)."""
    ref, tra = t["refined"], t["traditional"]

    def sig(x: dict[str, Any], k: int) -> str:
        return _f(x["sigma_mm_rms"][k] if x["sigma_mm_rms"] else None)

    rows = []
    for k, axis in enumerate("xyz"):
        v = ref["sigma_mm_rms"][k] if ref["sigma_mm_rms"] else None
        ok = None if v is None else v <= 0.05
        rows.append(
            _row(f"σ{axis} (rms over rings), tilt<=35", sig(ref, k), sig(tra, k), "<= 0.05 mm", ok)
        )
    mdm_r, mdm_t = ref["mean_dev_mm"], tra["mean_dev_mm"]
    rows.append(
        _row(
            "mean deviation from mean",
            _f(mdm_r),
            _f(mdm_t),
            "<= 0.07 mm (paper 0.134)",
            None if mdm_r is None else mdm_r <= 0.07,
        )
    )
    ratio_ok = None if not (mdm_r and mdm_t) else mdm_r <= mdm_t / 5
    rows.append(_row("  refined / traditional", "", "", "<= 1/5", ratio_ok))
    p95 = ref["error_mm"]["p95"]
    rows.append(
        _row(
            "entry-point error p95",
            _f(p95),
            _f(tra["error_mm"]["p95"]),
            "<= 0.5 mm",
            None if p95 is None else p95 <= 0.5,
        )
    )
    rows.append(
        _row(
            "entry-point error mean / max",
            f"{_f(ref['error_mm']['mean'])}/{_f(ref['error_mm']['max'])}",
            f"{_f(tra['error_mm']['mean'])}/{_f(tra['error_mm']['max'])}",
            "",
            None,
        )
    )
    nr = ref["normal_error_deg"]["p95"]
    rows.append(
        _row("normal error p95 (deg)", _f(nr, ".2f"), "-", "<= 2", None if nr is None else nr <= 2)
    )
    return rows


def _recall_rows(s: dict[str, Any]) -> list[str]:
    """Recall, failures and false positives; the 45-degree, distractor and oneshot scenes."""
    ref, tra = s["targets (tilt <= 35)"]["refined"], s["targets (tilt <= 35)"]["traditional"]
    dref, dtra = s["distractor-only"]["refined"], s["distractor-only"]["traditional"]
    r45r, r45t = s["tilt 45"]["refined"], s["tilt 45"]["traditional"]
    oref, otra = s["oneshot"]["refined"], s["oneshot"]["traditional"]
    return [
        _row(
            "recall",
            _f(ref["recall"], ".4f"),
            _f(tra["recall"], ".4f"),
            ">= 0.995",
            None if ref["recall"] is None else ref["recall"] >= 0.995,
        ),
        _row(
            "nearer than stereo reach (left out)",
            str(ref.get("beyond_reach", 0)),
            str(tra.get("beyond_reach", 0)),
            "-",
            None,
        ),
        _row(
            "failures (ring captures not located)",
            f"{ref['failures']}/{ref['captures']}",
            f"{tra['failures']}/{tra['captures']}",
            "(paper: 3/17 traditional)",
            None,
        ),
        _row(
            "false positives, scenes with rings",
            str(ref["false_positives"]),
            str(tra["false_positives"]),
            "",
            None,
        ),
        _row(
            "false positives, distractor-only",
            str(dref["false_positives"]),
            str(dtra["false_positives"]),
            "0",
            dref["false_positives"] == 0,
        ),
        _row(
            "recall at 45 deg",
            _f(r45r["recall"], ".4f"),
            _f(r45t["recall"], ".4f"),
            ">= 0.95",
            None if r45r["recall"] is None else r45r["recall"] >= 0.95,
        ),
        _row(
            "error p95 at 45 deg",
            _f(r45r["error_mm"]["p95"]),
            _f(r45t["error_mm"]["p95"]),
            "",
            None,
        ),
        _row(
            "oneshot: recall / error p95",
            f"{_f(oref['recall'], '.3f')}/{_f(oref['error_mm']['p95'])}",
            f"{_f(otra['recall'], '.3f')}/{_f(otra['error_mm']['p95'])}",
            "",
            None,
        ),
    ]


def latency_text(report: dict[str, Any]) -> str:
    """Per-stage p50/p95/p99 per scene."""
    lines = []
    processes = report.get("processes", 0)
    rings = f"{processes} processes" if processes else "the threads"
    for scene, stages in report["scenes"].items():
        lines.append(
            f"{scene} ({report['frames']} frames, {report['width']}x{report['height']}, "
            f"{report.get('detector', '?')} detector, {report.get('workers', 1)} thread(s), "
            f"rings on {rings})"
        )
        lines.append(f"  {'stage':<10} {'p50':>8} {'p95':>8} {'p99':>8} {'max':>8}   ms")
        for stage, q in stages.items():
            lines.append(
                f"  {stage:<10} {q['p50']:>8.2f} {q['p95']:>8.2f} {q['p99']:>8.2f} {q['max']:>8.2f}"
            )
    target = report["scenes"].get("4 rings", {}).get("total", {}).get("p50")
    if target is not None:
        lines.append(
            f"\n4 rings total p50 {target:.1f} ms (target <= 40 ms) "
            f"{'ok' if target <= 40 else 'NO'}"
        )
    detect = report["scenes"].get("4 rings", {}).get("detect", {}).get("p50")
    if detect is not None:
        lines.append(
            f"detect p50 {detect:.1f} ms, both images (target <= 10 ms) "
            f"{'ok' if detect <= 10 else 'NO'}"
        )
    return "\n".join(lines)
