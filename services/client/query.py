"""`slearn query`: ask the Engine from anywhere on the network: match, stats, dump.

    slearn query stats
    slearn query match --state 12,40,2511,3105 [--goals '[{"kind": "channels", "active": [4140]}]']
    slearn query match --from-world w0          # the next state that World publishes
    slearn query dump --out library.jsonl       # one line per sequence, states as channel lists
"""

from __future__ import annotations

import json

import numpy as np

from slearn.services.common.connect import open_session
from slearn.services.common.zenoh_config import add_zenoh_arguments, namespace, zenoh_config
from slearn.shared import keys
from slearn.shared import schemas as S
from slearn.shared.plans import SELECT_RULES


def add_arguments(p) -> None:
    add_zenoh_arguments(p)
    p.add_argument("--engine", default="main", help="engine id (default: main)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for an answer (default: 5)")
    sub = p.add_subparsers(dest="what", metavar="{match,stats,dump}")
    sub.required = True
    m = sub.add_parser("match", help="the best plan for a state")
    m.add_argument("--state", help="active channels, comma-separated (or @FILE holding them)")
    m.add_argument("--from-world", metavar="ID", help="use the next state World ID publishes")
    m.add_argument("--goals", help="goals as JSON (default: the goal flag)")
    m.add_argument("--select", choices=SELECT_RULES, default="length",
                   help="length: fewest moves first; weight: weight first; similarity: the nearest stored case first")
    sub.add_parser("stats", help="the engine's stats as JSON")
    d = sub.add_parser("dump", help="the whole library")
    d.add_argument("--out", required=True, help="file to write: .jsonl (readable) or .msgpack (the snapshot)")


def _state_from_world(session, ns: str, wid: str, layout, timeout: float):
    import time

    import zenoh

    # A ring of one: the newest state waits, older ones are dropped rather than held (a FIFO
    # that fills holds Zenoh's receiving thread; the one of 16 here logged an error under load).
    with session.declare_subscriber(keys.key(ns, keys.WORLD_STATE, wid), zenoh.handlers.RingChannel(1)) as sub:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            sample = sub.try_recv()
            if sample is not None:
                return S.decode_state(layout, S.unpack(sample.payload.to_bytes(), S.Limit.STATE)["state"])
            time.sleep(0.01)
    raise SystemExit(f"world {wid} published no state within {timeout} s")


def main(args) -> int:
    from slearn.services.client.client import ProtocolClient
    from slearn.shared.channels import ChannelLayout

    ns = namespace(args)
    with open_session(zenoh_config(args)) as session:
        client = ProtocolClient(session, ns, args.engine, args.timeout)
        try:
            stats = client.engine_stats()
        except RuntimeError as e:
            raise SystemExit(f"engine {args.engine}: {e}")
        layout = ChannelLayout.from_list(stats["world"]["layout"])
        if args.what == "stats":
            print(json.dumps(stats, default=str, indent=2))
        elif args.what == "match":
            if args.from_world:
                state = _state_from_world(session, ns, args.from_world, layout, args.timeout)
            elif args.state:
                text = open(args.state[1:]).read() if args.state.startswith("@") else args.state
                state = layout.sparse([int(x) for x in text.replace("\n", ",").split(",") if x.strip()])
            else:
                raise SystemExit("give --state or --from-world")
            goals = json.loads(args.goals) if args.goals else None
            reply = client.match(layout, [state], goals, args.select)
            plan = reply.get("plan")
            if plan is not None:
                n = int(stats["world"]["n_actuators"])
                plan["commands"] = np.frombuffer(plan["commands"], dtype=np.uint8).reshape(-1, n).tolist()
            print(json.dumps({"plan": plan, "candidates": reply["candidates"], "version": reply["version"],
                              "state": layout.describe(state)}, indent=2))
        else:
            snap = client.snapshot()
            n = int(stats["world"]["n_actuators"])
            if args.out.endswith(".msgpack"):
                with open(args.out, "wb") as f:
                    f.write(S.pack(snap))
            else:
                with open(args.out, "w") as f:
                    for seq in snap["sequences"]:
                        states = [s.tolist() for s in S.decode_states(layout, seq["states"])]
                        cmds = np.frombuffer(seq["commands"], dtype=np.uint8).reshape(-1, n).tolist()
                        f.write(json.dumps({**{k: v for k, v in seq.items() if k not in ("states", "commands")},
                                            "states": states, "commands": cmds}) + "\n")
            print(f"wrote {len(snap['sequences'])} sequences (version {snap['version']}) to {args.out}")
    return 0
