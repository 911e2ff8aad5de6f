"""docs/protocol.md is enough to write a client: its example runs against real services."""

import contextlib
import io
from pathlib import Path

from services_harness import local_cluster

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"


def doc_client_source(endpoint: str) -> str:
    section = DOC.read_text().split("## A client from this page alone")[1]
    code = "\n".join(line[4:] for line in section.splitlines() if line.startswith("    "))
    return code.replace("tcp/127.0.0.1:7447", endpoint).replace('"slearn/default"', '"slearn/test"')


def test_the_documented_client_queries_the_library_and_drives_a_world(tmp_path):
    services = local_cluster(tmp_path)
    try:
        services.engine(world="arm")
        services.world("w0", world="arm")
        client = services.client()
        services.wait(lambda: client.engine_stats() and client.world_info("w0"), 60, "engine and world")
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(doc_client_source(services.endpoint), "protocol.md", "exec"), {})
        lines = out.getvalue().splitlines()
        assert lines[0] == "0 sequences"
        assert len(lines) == 11  # 10 moves and the end of the task (truncated after 10 moves)
        assert client.world_info("w0")["counts"]["moves"] == 10
    finally:
        services.close()
