"""Several seeds of one experiment: one child process per seed, then median and range.

The paper reports one learning run per result; on the arm world a run's milestones move by
tens of thousands of moves from one seed to the next, so a figure needs several seeds
beside it. ``slearn experiment NAME --seeds 0-4`` runs ``slearn experiment NAME --seed S
--out OUT/seed-S`` (every other flag the same) as a new process per seed, at most
``--jobs`` at a time, and writes ``OUT/result.json``: each seed's result, or its failure
(exit code and the end of its stderr; the other seeds are kept), and a summary.

The summary covers the figures an experiment declares in a module-level ``SUMMARY``
(``{path: kind}``, a path such as ``"first_reach.25"`` or ``"runs.*.p"`` into its result,
``*`` standing for every key at that level); without one, :data:`DEFAULT_SUMMARY`. For a
``"value"`` it gives the median, min and max over the seeds that have it. For a ``"reach"``
(the move at which a mark was first reached, None when never) it gives how many seeds
reached it, min and max over those, and the median over all seeds with "not reached"
ranked after every reached value: the usual median while both middle seeds reached it, the
lower middle one when exactly half did, and None when fewer than half did.
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from slearn.services.experiments.common import MARKS, commit, json_default

RUN_FIGURES = {**{f"first_reach.{m}": "reach" for m in MARKS},
               "p": "value", "max_p": "value", "moves": "value", "seconds": "value"}
DEFAULT_SUMMARY = {prefix + path: kind for prefix in ("", "runs.*.", "training.*.") for path, kind in RUN_FIGURES.items()}
"""One learning run's figures, for a result that is one run or holds runs by name under
``runs`` or ``training`` (as :func:`~slearn.services.experiments.common.compare` makes them)."""
TAIL = 2000
"""Characters of a failed seed's stderr kept in the result."""


def parse_seeds(text: str) -> list[int]:
    """``"0,1,2"``, ``"0-4"`` or a mix (``"0-2,7"``): the seeds in order, each once."""
    seeds: list[int] = []
    for part in (x.strip() for x in text.split(",")):
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"{part!r}: a seed is a number >= 0, a range is FIRST-LAST")
        first, last = int(lo), int(hi) if sep else int(lo)
        if last < first:
            raise ValueError(f"{part!r}: a range runs upwards")
        seeds += [s for s in range(first, last + 1) if s not in seeds]
    return seeds


# -- the summary --------------------------------------------------------------------------

def at_path(doc: Any, path: str) -> dict[str, Any]:
    """``{concrete path: value}`` for every match of ``path`` in ``doc`` (``*``: any key)."""
    found = {"": doc}
    for key in path.split("."):
        nxt = {}
        for where, node in found.items():
            if not isinstance(node, dict):
                continue
            for k in (node if key == "*" else [key] if key in node else []):
                nxt[f"{where}.{k}" if where else str(k)] = node[k]
        found = nxt
    return {k: v for k, v in found.items() if v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))}


def median_reach(values: list[int | float | None]) -> float | None:
    """The median with None ("not reached") ranked last: see the module's docstring."""
    n, got = len(values), sorted(v for v in values if v is not None)
    if not n or 2 * len(got) < n:
        return None
    lo, hi = (n - 1) // 2, n // 2
    if lo == hi or hi >= len(got):
        return got[lo]
    return (got[lo] + got[hi]) / 2


def spread(values: list, kind: str = "value") -> dict[str, Any]:
    """Median and range of one figure over the seeds (None: a seed without it), as the
    module's docstring says for a ``"value"`` and a ``"reach"``."""
    got = [v for v in values if v is not None]
    if kind == "reach":
        return {"median": median_reach(values), "min": min(got, default=None), "max": max(got, default=None),
                "reached": len(got), "n": len(values)}
    return {"median": statistics.median(got) if got else None, "min": min(got, default=None),
            "max": max(got, default=None), "n": len(got)}


def summarise(results: list[dict], declared: dict[str, str]) -> dict[str, dict]:
    """Median and range over the seeds' results of every declared figure (see above)."""
    per: dict[str, tuple[str, list]] = {}
    for res in results:
        for path, kind in declared.items():
            for concrete, value in at_path(res, path).items():
                per.setdefault(concrete, (kind, []))[1].append(value)
    out = {}
    for key, (kind, values) in per.items():
        if kind == "reach" or any(v is not None for v in values):
            out[key] = spread(values, kind)
    return out


def cut_short(doc: Any) -> bool:
    """Whether any learning run in a result stopped at the time cap (``"stopped_early": true``)."""
    if isinstance(doc, dict):
        return doc.get("stopped_early") is True or any(cut_short(v) for v in doc.values())
    return isinstance(doc, list) and any(cut_short(v) for v in doc)


def _num(x) -> str:
    if x is None:
        return "none"
    return f"{x:,.0f}" if abs(x) >= 100 or float(x).is_integer() else f"{x:.2f}"


def table(summary: dict[str, dict]) -> list[str]:
    """The summary as lines: ``key: median M (range A-B)``, and how many reached a mark."""
    lines = []
    for key, s in summary.items():
        if s["min"] is None:
            lines.append(f"{key}: reached by none of {s['n']} seeds")
            continue
        line = f"{key}: median {_num(s['median'])} (range {_num(s['min'])} - {_num(s['max'])})"
        lines.append(line + (f", reached by {s['reached']} of {s['n']} seeds" if "reached" in s else ""))
    return lines


# -- the runs -----------------------------------------------------------------------------

@dataclass
class Child:
    """One seed's command, running or done."""

    seed: int
    folder: Path
    proc: subprocess.Popen
    started: float


def _spawn(argv: list[str], seed: int, folder: Path) -> Child:
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "stdout.txt", "wb") as out, open(folder / "stderr.txt", "wb") as err:
        # A new program (fork and exec at once): no copy of this process's Zenoh state runs on.
        proc = subprocess.Popen(argv, stdout=out, stderr=err, stdin=subprocess.DEVNULL)
    return Child(seed, folder, proc, time.monotonic())


def _outcome(child: Child, code: int) -> dict[str, Any]:
    rec: dict[str, Any] = {"seed": child.seed, "folder": child.folder.name, "exit_code": code,
                           "wall_seconds": round(time.monotonic() - child.started, 1)}
    doc = None
    if code == 0:
        try:
            doc = json.loads((child.folder / "result.json").read_text())
        except (OSError, ValueError) as e:
            rec["error"] = f"result.json unreadable: {e}"
    if doc is None:
        err = (child.folder / "stderr.txt").read_bytes()[-TAIL:].decode("utf-8", "replace")
        return {**rec, "ok": False, "stderr_tail": err}
    return _done(rec, doc)


def _done(rec: dict[str, Any], doc: dict[str, Any]) -> dict[str, Any]:
    """A seed's outcome from the result.json its command wrote."""
    return {**rec, "ok": True, "commit": doc.get("commit"), "seconds": doc.get("seconds"), "results": doc["results"]}


def finished(folder: Path, seed: int, same: dict[str, Any]) -> dict[str, Any] | None:
    """The outcome of a seed's earlier run in ``folder``, when it finished with the figures
    of ``same`` (experiment, quick, budget, minutes cap, settings) and that seed; else None."""
    try:
        doc = json.loads((folder / "result.json").read_text())
    except (OSError, ValueError):
        return None
    if doc.get("seed") != seed or "results" not in doc or any(doc.get(k) != v for k, v in same.items()):
        return None
    return _done({"seed": seed, "folder": folder.name, "exit_code": 0, "wall_seconds": doc.get("seconds"),
                  "resumed": True}, doc)


def run_children(argv_for, seeds: list[int], out: Path, jobs: int, say, kept=lambda seed, folder: None) -> list[dict]:
    """Each seed's command (``argv_for(seed, folder)``), at most ``jobs`` at once; their outcomes in
    seed order. A seed for which ``kept`` gives an outcome is not run again. SIGINT or SIGTERM
    stops the children still running (they count as failed)."""
    stop = threading.Event()
    old = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, lambda *_: stop.set())
    pending, running, done = [], [], {}
    for seed in seeds:
        earlier = kept(seed, out / f"seed-{seed}")
        if earlier is None:
            pending.append(seed)
        else:
            done[seed] = earlier
            say(f"seed {seed} kept from an earlier run: {earlier['results'].get('headline', '')}")
    try:
        while (pending or running) and not stop.is_set():
            while pending and len(running) < jobs:
                seed = pending.pop(0)
                running.append(_spawn(argv_for(seed, out / f"seed-{seed}"), seed, out / f"seed-{seed}"))
            stop.wait(0.2)
            for child in [c for c in running if c.proc.poll() is not None]:
                running.remove(child)
                done[child.seed] = rec = _outcome(child, child.proc.returncode)
                what = rec["results"].get("headline", "") if rec["ok"] else f"FAILED, exit code {rec['exit_code']}"
                say(f"seed {child.seed} done ({len(done)} of {len(seeds)}, {rec['wall_seconds']:.0f} s): {what}")
    finally:
        for child in running:
            child.proc.terminate()
        for child in running:
            try:
                child.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                child.proc.kill()
                child.proc.wait()
            done[child.seed] = _outcome(child, child.proc.returncode)
        for sig, handler in old.items():
            signal.signal(sig, handler)
    for seed in pending:
        done[seed] = {"seed": seed, "ok": False, "exit_code": None, "stderr_tail": "not started: the command was stopped"}
    return [done[s] for s in seeds]


def main(args, mod, flags: list[str], command: str, record: dict[str, Any]) -> int:
    """Run ``args.seeds`` as children with ``flags``; write OUT/result.json; 1 if a seed failed."""
    seeds = list(args.seeds)
    out = Path(args.out or f"runs/experiment-{args.experiment}-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    jobs = max(1, args.jobs or os.cpu_count() or 1)
    t0, started, code = time.monotonic(), time.strftime("%Y-%m-%dT%H:%M:%S"), commit()

    def argv_for(seed: int, folder: Path) -> list[str]:
        return [sys.executable, "-m", "slearn.services.cli", "experiment", args.experiment, *flags,
                "--seed", str(seed), "--out", str(folder)]

    if not args.quiet:
        print(f"{command}: seeds {', '.join(map(str, seeds))}, {jobs} at a time", file=sys.stderr, flush=True)
    same = {"experiment": args.experiment, "quick": args.quick, **record}
    kept = (lambda seed, folder: finished(folder, seed, same)) if getattr(args, "resume", False) else (lambda *_: None)
    runs = run_children(argv_for, seeds, out, jobs, lambda msg: print(msg, flush=True), kept)
    ok = [r for r in runs if r["ok"]]
    summary = summarise([r["results"] for r in ok], getattr(mod, "SUMMARY", DEFAULT_SUMMARY))
    failed = [r["seed"] for r in runs if not r["ok"]]
    capped = [r["seed"] for r in ok if cut_short(r["results"])]
    doc = {"experiment": args.experiment, "command": command, "seeds": runs, "quick": args.quick, **record,
           "jobs": jobs, "started": started, "seconds": round(time.monotonic() - t0, 1), "commit": code,
           "python": sys.version.split()[0], "failed": failed, "stopped_early": capped, "summary": summary,
           "table": table(summary)}
    doc["headline"] = f"{len(ok)} of {len(seeds)} seeds ran" + "".join(
        f" ({what}: {', '.join(map(str, which))})" for what, which in
        (("failed", failed), ("a run stopped at the time cap", capped)) if which)
    result = out / "result.json"
    result.write_text(json.dumps(doc, indent=1, default=json_default))  # kept should aggregate fail
    if hasattr(mod, "aggregate") and ok:
        doc["headline"] += f"; {mod.aggregate(out, doc)}"
        result.write_text(json.dumps(doc, indent=1, default=json_default))
    print(f"{args.experiment}: {doc['headline']}")
    for line in doc["table"]:
        print(f"  {line}")
    print(f"run folder: {out} (result.json, seed-S/ per seed)")
    return 1 if failed else 0
