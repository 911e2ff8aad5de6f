"""`slearn bench ingest`: the Engine's ingest on recorded arm episodes, in one process.

`slearn bench pipeline` loads the Engine with synthetic episodes (random commands, no plans),
which never meet the library's costly rules: the redundancy test of a trail against stored
sequences with the same commands, plan outcomes that weaken, prune and add failure
records. This bench records the episodes of a real learning run (`slearn learn`'s serial
runner on the arm, kinematic motion, the default settings otherwise) and replays them, in
the order they happened, into a fresh library and into a fresh Engine, so that the library
passes through the same states and every plan names a sequence it holds:

1. the library alone (``SequenceLibrary.ingest``): the rules' cost;
2. the Engine (``Engine.ingest_batch``): each episode encoded as a Planner sends it, in
   batches of 64, decoded and validated, applied, journaled with fsync, acknowledged.

Both are timed by the wall clock over the whole replay; ``--repeats`` alternates them and
reports the medians.

    slearn bench ingest --moves 30000 --json
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time

from slearn.services.world import describe_world
from slearn.shared import schemas as S

BATCH = 64
"""Episodes per ingest request, as a Planner's sender batches them."""


def add_arguments(p) -> None:
    p.add_argument("--moves", type=int, default=30_000, help="moves of the recorded run (default: 30,000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=3, help="alternating replays of each kind (default: 3)")
    p.add_argument("--json", action="store_true", help="end with one JSON line")
    p.add_argument("--out", help="also write the JSON here")


def record(moves: int, seed: int) -> list:
    """The episodes of a serial arm run, in the order its library ingested them."""
    from slearn.services.runner_serial import LearnConfig, make_runner

    runner = make_runner(LearnConfig(world="arm", moves=moves, seed=seed, world_config={"motion": "kinematic"}))
    episodes, ingest = [], runner.library.ingest

    def recording(episode):
        episode.worker = episode.worker or "w0"  # the serial runner names none; a Planner names its World
        episodes.append(episode)
        return ingest(episode)

    runner.library.ingest = recording
    try:
        runner.run()
    finally:
        runner.close()
    return episodes


def replay_library(episodes, n_channels: int) -> tuple[float, dict]:
    from slearn.shared.library import SequenceLibrary

    library = SequenceLibrary(n_channels)
    t0 = time.perf_counter()
    for ep in episodes:
        library.ingest(ep)
    return time.perf_counter() - t0, library.stats()


def replay_engine(payloads: list[bytes], world: dict) -> tuple[float, int]:
    from slearn.services.engine.engine import Engine, EngineConfig

    with tempfile.TemporaryDirectory() as tmp:
        engine = Engine(world, EngineConfig(data_dir=tmp))
        acked = 0
        t0 = time.perf_counter()
        for payload in payloads:
            replies, _ = engine.ingest_batch([payload])
            acked += len(S.unpack(replies[0], S.Limit.ACK)["ids"])
        seconds = time.perf_counter() - t0
        engine.close(save=False)
    return seconds, acked


def main(args) -> int:
    from slearn.shared.channels import ChannelLayout

    world = describe_world("arm", motion="kinematic")
    layout = ChannelLayout.from_list(world["layout"])
    print(f"recording {args.moves:,} moves of the arm (seed {args.seed}) ...", flush=True)
    episodes = record(args.moves, args.seed)
    encoded = [S.encode_episode(ep, layout, f"bench:{i}") for i, ep in enumerate(episodes)]
    payloads = [S.pack({"t": "batch", "episodes": encoded[i : i + BATCH]}) for i in range(0, len(encoded), BATCH)]
    lib_s, eng_s, stats, acked = [], [], {}, 0
    for k in range(args.repeats):
        seconds, stats = replay_library(episodes, layout.size)
        lib_s.append(seconds)
        seconds, acked = replay_engine(payloads, world)
        eng_s.append(seconds)
        print(f"replay {k + 1}: library {len(episodes) / lib_s[-1]:,.0f} episodes/s, "
              f"engine {acked / eng_s[-1]:,.0f} episodes/s (journaled, acknowledged)", flush=True)
    n = len(episodes)
    result = {"moves": args.moves, "seed": args.seed, "episodes": n, "acknowledged": acked,
              "library_episodes_per_s": n / statistics.median(lib_s),
              "engine_episodes_per_s": acked / statistics.median(eng_s),
              "library_runs": [n / s for s in lib_s], "engine_runs": [acked / s for s in eng_s],
              "library": stats}
    print(f"library {result['library_episodes_per_s']:,.0f} episodes/s, engine {result['engine_episodes_per_s']:,.0f} "
          f"episodes/s over {n:,} recorded episodes ({stats['sequences']:,} sequences at the end)", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    if args.json:
        print(json.dumps(result))
    return 0
