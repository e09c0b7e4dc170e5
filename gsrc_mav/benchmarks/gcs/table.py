"""The bench's table: per link and operation, the lower bound and, per profile, done of tried, the median seconds
of those done (commands: the round trip's p50 and p99) and the retries of all trials."""

from __future__ import annotations

import math
import statistics

from .vehicle import N_PARAMS


def summarise(rows: list[dict]) -> dict:
    """A profile's trials of one operation: done of all, the median seconds of those done, retries in all."""
    done = [r for r in rows if r["outcome"] == "done"]
    times = [r["rtt"] if r["op"] == "command" else r["seconds"] for r in done]
    known = [r["retries"] for r in rows if r.get("retries") is not None]
    out = {"done": len(done), "n": len(rows), "retries": sum(known) if known else None,
           "gave_up": sum(r["outcome"] == "gave_up" for r in rows),
           "capped": sum(r["outcome"] == "capped" for r in rows),
           "median_s": statistics.median(times) if times else None}
    if rows and rows[0]["op"] == "command" and times:
        s = sorted(times)
        out["p50_s"] = s[len(s) // 2] if len(s) % 2 else statistics.median(s)
        out["p99_s"] = s[min(len(s) - 1, math.ceil(0.99 * len(s)) - 1)]
    return out


def table(doc: dict) -> list[str]:
    """The table, 76 columns: per link and operation, the lower bound and, per profile, done of trials, the median
    seconds of those done (commands: the round trip's p50 and p99) and the retries of all trials."""
    profiles = list(doc["profiles"])
    top = f"{'':<36}" + "".join(f" {p:-^19}" for p in profiles)
    head = f"{'link':<13}{'operation':<16}{'bound s':>7}" + f" {'ok':>6} {'s':>6} {'retry':>5}" * len(profiles)
    lines = [f"bench gcs: realistic scenario, ArduPilot stub ({N_PARAMS} parameters at {doc['param_rate']:g}/s),",
             f"  pymavlink with each profile's timeouts and retries; {doc['trials']} trial(s), {doc['commands']} "
             f"commands a trial,", f"  an operation capped at {doc['max_op_s']:g} s; ok = done / tried, s = median "
             f"of those done (commands: ms)", top, head, "-" * len(head)]
    for name, link in doc["links"].items():
        for by_profile in link["ops"].values():
            labels = sorted({r["op"] for rows in by_profile.values() for r in rows},
                            key=lambda x: (not x.endswith("up"), x))
            for label in labels:
                sums = {p: summarise([r for r in by_profile.get(p, []) if r["op"] == label]) for p in profiles}
                # a command's round trip in ms (bound included), the rest in s
                rows = [("", "median_s")] if label != "command" else [(" p50 ms", "p50_s"), (" p99 ms", "p99_s")]
                unit = 1e3 if label == "command" else 1.0
                for suffix, key in rows:
                    line = f"{name:<13}{label + suffix:<16}{unit * link['bounds_s'].get(label, 0.0):>7.2f}"
                    for p in profiles:
                        sm = sums[p]
                        t = None if sm.get(key) is None else unit * sm[key]
                        ok = f"{sm['done']}/{sm['n']}" if sm["n"] else "-"
                        retries = "-" if sm["retries"] is None else sm["retries"]
                        line += f" {ok:>6} {'-' if t is None else f'{t:.2f}':>6} {retries:>5}"
                    lines.append(line)
        whys = {}
        for op_rows in link["ops"].values():
            for p, rows in op_rows.items():
                for r in rows:
                    if r["outcome"] != "done":
                        whys.setdefault((r["op"], p), []).append(r.get("why") or r["outcome"])
        for (op, p), why in whys.items():
            lines.append(f"{name:<13}{op} {p}: {len(why)} not done: " + "; ".join(dict.fromkeys(why))[:200])
        check = link["accounts_add_up"]
        lines.append(f"{name:<13}radio accounts add up: "
                     + ("- (no radio)" if check is None else f"{'yes' if check else 'NO'}; GCS counts agree: "
                        f"{'yes' if link['gcs_counts_agree'] else 'NO'}"))
    return lines
