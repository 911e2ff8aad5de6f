"""`slearn status`: the live Worlds, Planners and Engine of a namespace, with their figures.

    slearn status --connect tcp/127.0.0.1:7447
    slearn status --json
"""

from __future__ import annotations

import json

from slearn.services.common.connect import open_session
from slearn.services.common.zenoh_config import add_zenoh_arguments, namespace, zenoh_config


def add_arguments(p) -> None:
    add_zenoh_arguments(p)
    p.add_argument("--engine", default="main", help="engine id (default: main)")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for each answer (default: 3)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def collect(client) -> dict:
    out = {"worlds": client.alive("world"), "planners": client.alive("planner"), "engines": client.alive("engine")}
    out["engine"] = None
    if client.engine in out["engines"]:
        try:
            out["engine"] = client.engine_stats()
        except RuntimeError as e:
            out["engine_error"] = str(e)
    out["planner_stats"] = {}
    for pid in out["planners"]:
        try:
            out["planner_stats"][pid] = client.planner_stats(pid)
        except RuntimeError as e:
            out["planner_stats"][pid] = {"error": str(e)}
    return out


def render(st: dict) -> str:
    lines = [f"worlds   ({len(st['worlds'])}): {' '.join(st['worlds']) or '-'}",
             f"planners ({len(st['planners'])}): {' '.join(st['planners']) or '-'}",
             f"engines  ({len(st['engines'])}): {' '.join(st['engines']) or '-'}"]
    e = st.get("engine")
    if e:
        lib = e["library"]
        lines.append(f"library: {lib['sequences']} sequences ({lib['success_sequences']} success, "
                     f"{lib['failure_sequences']} failure), {lib['states']} states, version {lib['version']}, "
                     f"{lib['episodes']} episodes; errors {e['errors_total']}")
        c = e.get("curriculum")
        if c:
            lines.append(f"pool curriculum: p {c['p']:.2f}, n_s {c['n_s']} of the last 100 moves, "
                         f"{c['moves']:,} moves counted (Eq. 2 over every World)")
    for pid, ps in st["planner_stats"].items():
        if "error" in ps:
            lines.append(f"planner {pid}: {ps['error']}")
            continue
        scope = "the pool's p" if ps.get("scope", "world") == "pool" else "a p per world"
        lines.append(f"planner {pid}: {ps['moves']} moves, library replica {ps['library']} (version {ps['version']}), "
                     f"{ps['pending_episodes']} episodes pending, {scope}")
        for wid, w in ps["worlds"].items():
            lines.append(f"  world {wid}: p {w['p']:.2f}, {w['moves']} moves, success {w['success_rate'] * 100:.0f}% "
                         f"of the last 100, {'alive' if w['alive'] else 'GONE'}")
    return "\n".join(lines)


def main(args) -> int:
    from slearn.services.client.client import ProtocolClient

    with open_session(zenoh_config(args)) as session:
        st = collect(ProtocolClient(session, namespace(args), args.engine, args.timeout))
    print(json.dumps(st, default=str) if args.json else render(st))
    return 0
