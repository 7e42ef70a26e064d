"""Paired comparison of two evaluation runs on the same configurations.

``python -m diffskill_ros.evaluation.compare A.json B.json [--json]``: A and B are the JSON files
that ``python -m diffskill_ros.evaluate`` writes (``<out>/<task>_<method>.json``). Episodes are
paired by configuration index; only indices in both count. Printed: per configuration the two NIs,
plans and NI after each skill; then the paired mean difference B - A with its standard error (the
std of the differences / sqrt(n), ddof 1), the success counts, and the same means per stage. Paired
differences are what a retrain or a planner change should be judged by: single episodes move by
up to ~0.8 NI with the same plan (docs/RESULTS.md, session 14), so unpaired means of 20 mislead.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, Sequence


def load_run(path: str | Path) -> dict[str, Any]:
    """An ``evaluate`` JSON document. Raises ValueError naming the file if it is not one."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not readable as JSON ({e})") from e
    if not isinstance(doc, dict) or not isinstance(doc.get("episodes"), list):
        raise ValueError(f"{path}: not an evaluate run (no 'episodes' list)")
    return doc


def _plan(row: dict[str, Any]) -> str:
    skills = (row.get("plan") or {}).get("skills")
    return " -> ".join(skills) if skills else "-"


def compare(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Pair two runs' episodes by configuration index.

    Returns:
        {'n', 'a_mean', 'b_mean', 'diff_mean', 'diff_se', 'a_success', 'b_success', 'rows', 'by_stage'};
        each row {'index', 'stage', 'a', 'b', 'diff', 'a_plan', 'b_plan', 'a_after_skill', 'b_after_skill'}.

    Raises:
        ValueError: no configuration index in common, or one index with different stages in A and B
            (runs of different generator versions).
    """
    ea = {int(e["index"]): e for e in a["episodes"]}
    eb = {int(e["index"]): e for e in b["episodes"]}
    common = sorted(set(ea) & set(eb))
    if not common:
        raise ValueError("the two runs share no configuration index")
    rows = []
    for i in common:
        x, y = ea[i], eb[i]
        if x.get("stage") != y.get("stage"):
            raise ValueError(f"configuration {i}: stage {x.get('stage')} in A but {y.get('stage')} in B "
                             f"(different generator versions?)")
        rows.append({"index": i, "stage": x.get("stage", ""), "a": float(x["normalized_improvement"]),
                     "b": float(y["normalized_improvement"]),
                     "diff": float(y["normalized_improvement"]) - float(x["normalized_improvement"]),
                     "a_plan": _plan(x), "b_plan": _plan(y), "a_success": bool(x["success"]),
                     "b_success": bool(y["success"]), "a_after_skill": x.get("ni_after_skill"),
                     "b_after_skill": y.get("ni_after_skill")})

    def stats(rs: Sequence[dict[str, Any]]) -> dict[str, Any]:
        d = [r["diff"] for r in rs]
        m = sum(d) / len(d)
        se = math.sqrt(sum((v - m) ** 2 for v in d) / (len(d) - 1) / len(d)) if len(d) > 1 else float("nan")
        return {"n": len(rs), "a_mean": sum(r["a"] for r in rs) / len(rs), "b_mean": sum(r["b"] for r in rs) / len(rs),
                "diff_mean": m, "diff_se": se, "a_success": sum(r["a_success"] for r in rs),
                "b_success": sum(r["b_success"] for r in rs)}

    stages = sorted({r["stage"] for r in rows})
    return {**stats(rows), "rows": rows, "by_stage": {s: stats([r for r in rows if r["stage"] == s]) for s in stages}}


def render(result: dict[str, Any], a_name: str = "A", b_name: str = "B") -> str:
    """Markdown: per-configuration table, then the paired summary and the per-stage means."""
    def after(v):
        return " / ".join(f"{x:.2f}" for x in v) if v else "-"
    out = [f"A = {a_name}", f"B = {b_name}", "",
           "| config | stage | A NI | A plan | A NI after each skill | B NI | B plan | B NI after each skill | B - A |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        out.append(f"| {r['index']} | {r['stage']} | {r['a']:.3f} | {r['a_plan']} | {after(r['a_after_skill'])} | "
                   f"{r['b']:.3f} | {r['b_plan']} | {after(r['b_after_skill'])} | {r['diff']:+.3f} |")

    def line(label, s):
        return (f"{label}: n {s['n']}, A {s['a_mean']:.3f}, B {s['b_mean']:.3f}, paired B - A {s['diff_mean']:+.3f} "
                f"(standard error {s['diff_se']:.3f}), successes A {s['a_success']} B {s['b_success']}")
    out += ["", line("all", result)]
    if len(result["by_stage"]) > 1:
        out += [line(st, s) for st, s in result["by_stage"].items()]
    return "\n".join(out)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m diffskill_ros.evaluation.compare",
                                 description=__doc__.split("\n\n")[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", help="baseline run: an evaluate JSON (<out>/<task>_<method>.json)")
    ap.add_argument("b", help="the run compared with it")
    ap.add_argument("--json", action="store_true", help="print one JSON line instead of the tables")
    return ap


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    args = build_parser().parse_args(argv)
    try:
        result = compare(load_run(args.a), load_run(args.b))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(result) if args.json else render(result, args.a, args.b))
    return 0


if __name__ == "__main__":
    sys.exit(main())
