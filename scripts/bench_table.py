"""One markdown table of DiSCo's and PyTorch's timings of the same calls, from a DiSCo JSON
(`"source": "disco"`, with an optional `"limits": {"read_gbps", "gemm_gflops"}` measured by
`disco bench roofline`) and one written by scripts/bench_torch.py:

    python3 scripts/bench_table.py DISCO.json[,DISCO2.json…] TORCH.json[,TORCH2.json…] > table.md

Several comma-separated files per side are rounds of the same measurement (alternated by
scripts/bench_vs_torch.sh): each time and limit is then the median over the rounds, and a
column gives the range of the per-round ratios (round i of one side against round i of the
other), which shows how much the machine moved between runs.

ratio = PyTorch ms / disco ms (above 1: disco is faster). A call's limit is the time it would
take at the machine's limits, max(flops / GEMM rate, bytes / read bandwidth); a fraction is
that limit over the measured time (1 would be as fast as the machine allows). The flops and
bytes are the disco side's where it gives them, else the torch side's. Cells that cannot be
computed (an id in one file only, no limits, no flops or bytes) show "—".
"""

from __future__ import annotations

import json
import sys

DASH = "—"


def load(path: str, source: str) -> dict:
    """The report in `path`, checked to come from `source` so the two files cannot be swapped."""
    with open(path) as f:
        report = json.load(f)
    if report.get("source") != source:
        sys.exit(f"{path}: expected \"source\": \"{source}\", found {report.get('source')!r}")
    return report


def median(values: list[float]) -> float:
    values = sorted(values)
    mid = len(values) // 2
    return values[mid] if len(values) % 2 else (values[mid - 1] + values[mid]) / 2


def merged(reports: list[dict]) -> dict:
    """One report from rounds of the same one: per id the median time, per limit the median;
    each row keeps its rounds' times (`rounds_ms`) for the ratio range."""
    first = reports[0]
    rows: dict[str, dict] = {}
    for report in reports:
        for row in report["results"]:
            rows.setdefault(row["id"], {**row, "rounds_ms": []})["rounds_ms"].append(row["ms"])
    for row in rows.values():
        row["ms"] = median(row["rounds_ms"])
    out = {**first, "results": list(rows.values()), "rounds": len(reports)}
    limits = [r["limits"] for r in reports if r.get("limits")]
    if limits:
        out["limits"] = {k: median([l[k] for l in limits]) for k in limits[0]}
    return out


def by_id(report: dict) -> dict[str, dict]:
    return {r["id"]: r for r in report["results"]}


def limit_s(flops: float | None, nbytes: float | None, limits: dict | None) -> float | None:
    """The machine-limited time of a call, from whichever of flops and bytes are known."""
    if not limits:
        return None
    bounds = []
    if flops:
        bounds.append(flops / (limits["gemm_gflops"] * 1e9))
    if nbytes:
        bounds.append(nbytes / (limits["read_gbps"] * 1e9))
    return max(bounds) if bounds else None


def first_known(key: str, *rows: dict | None):
    """`key` of the first row that has a value for it (the disco row comes first)."""
    for row in rows:
        if row and row.get(key) is not None:
            return row[key]
    return None


def fmt_ms(ms: float | None) -> str:
    if ms is None:
        return DASH
    return f"{ms:.0f}" if ms >= 100 else f"{ms:.1f}" if ms >= 10 else f"{ms:.2f}"


def fraction(limit: float | None, row: dict | None) -> str:
    if limit is None or not row:
        return DASH
    return f"{limit / (row['ms'] / 1e3):.2f}"


def ratio_range(disco: dict | None, torch: dict | None) -> str:
    """min–max of the per-round ratios, pairing round i of each side."""
    if not (disco and torch):
        return DASH
    ratios = [t / d for d, t in zip(disco.get("rounds_ms", []), torch.get("rounds_ms", []))]
    return f"{min(ratios):.2f}–{max(ratios):.2f}" if ratios else DASH


def table_row(call_id: str, disco: dict | None, torch: dict | None, limits: dict | None,
              rounds: bool) -> str:
    limit = limit_s(first_known("flops", disco, torch), first_known("bytes", disco, torch), limits)
    ratio = f"{torch['ms'] / disco['ms']:.2f}" if disco and torch else DASH
    cells = [call_id, str(first_known("batch", disco, torch)),
             fmt_ms(torch and torch["ms"]), fmt_ms(disco and disco["ms"]), ratio]
    if rounds:
        cells.append(ratio_range(disco, torch))
    cells += [fraction(limit, disco), fraction(limit, torch)]
    return "| " + " | ".join(cells) + " |"


def table(disco_report: dict, torch_report: dict) -> str:
    """Rows in the torch file's order, then any ids only the disco file has."""
    disco, torch = by_id(disco_report), by_id(torch_report)
    ids = list(torch) + [i for i in disco if i not in torch]
    limits = disco_report.get("limits")
    rounds = min(disco_report.get("rounds", 1), torch_report.get("rounds", 1)) > 1
    range_head, range_rule = (" ratio per round |", " ---: |") if rounds else ("", "")
    lines = [f"| id | batch | PyTorch ms | disco ms | ratio |{range_head} disco of limit | "
             "PyTorch of limit |",
             f"| --- | ---: | ---: | ---: | ---: |{range_rule} ---: | ---: |"]
    lines += [table_row(i, disco.get(i), torch.get(i), limits, rounds) for i in ids]
    return "\n".join(lines)


def header(disco_report: dict, torch_report: dict) -> str:
    """Where each side was measured, so a pasted table keeps it."""
    limits = disco_report.get("limits")
    lines = [f"- disco: {disco_report.get('version', '?')}, {disco_report.get('threads', '?')} threads, "
             f"{disco_report.get('machine', '?')}",
             f"- PyTorch: {torch_report.get('version', '?')}, {torch_report.get('threads', '?')} threads, "
             f"{torch_report.get('machine', '?')}"]
    if limits:
        lines.append(f"- limits: read {limits['read_gbps']:.1f} GB/s, GEMM {limits['gemm_gflops']:.1f} GFLOP/s")
    rounds = min(disco_report.get("rounds", 1), torch_report.get("rounds", 1))
    if rounds > 1:
        lines.append(f"- {rounds} alternated rounds: medians; the limits' medians too")
    return "\n".join(lines)


def main() -> None:
    if len(sys.argv) != 3:
        sys.exit("usage: " + __doc__.split("\n\n")[1].strip())
    disco_report = merged([load(p, "disco") for p in sys.argv[1].split(",")])
    torch_report = merged([load(p, "torch") for p in sys.argv[2].split(",")])
    print(header(disco_report, torch_report))
    print()
    print(table(disco_report, torch_report))


if __name__ == "__main__":
    main()
