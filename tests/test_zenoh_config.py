"""The Zenoh flags every service takes become the session config they say."""

import argparse
import json
import time

import pytest

from _zenoh_harness import until_received, wait_for
from slearn.services.common.zenoh_config import DEFAULT_ENDPOINT, add_zenoh_arguments, zenoh_config


def parse(*argv, mode="client"):
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, default_mode=mode)
    return p.parse_args(list(argv))


def get(conf, key):
    return json.loads(conf.get_json(key))


def test_defaults_connect_to_the_local_router_with_scouting_off():
    conf = zenoh_config(parse())
    assert get(conf, "mode") == "client"
    assert get(conf, "connect/endpoints") == [DEFAULT_ENDPOINT]
    assert get(conf, "scouting/multicast/enabled") is False


def test_flags_set_mode_endpoints_and_credentials(tmp_path, monkeypatch):
    pw = tmp_path / "pw"
    pw.write_text("s3cret\n")
    conf = zenoh_config(parse("--mode", "peer", "-e", "tcp/10.0.0.1:7447", "-l", "tcp/127.0.0.1:0",
                              "--user", "world-w0", "--password-file", str(pw)))
    assert get(conf, "mode") == "peer"
    assert get(conf, "connect/endpoints") == ["tcp/10.0.0.1:7447"]
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert get(conf, "transport/auth/usrpwd/user") == "world-w0"
    assert get(conf, "transport/auth/usrpwd/password") == "s3cret"
    monkeypatch.setenv("SLEARN_ZENOH_PASSWORD", "from-env")
    assert get(zenoh_config(parse("--user", "u")), "transport/auth/usrpwd/password") == "from-env"
    monkeypatch.delenv("SLEARN_ZENOH_PASSWORD")
    with pytest.raises(SystemExit):
        zenoh_config(parse("--user", "u"))


def test_a_config_file_is_the_base(tmp_path):
    f = tmp_path / "c.json5"
    f.write_text('{ mode: "peer", connect: { endpoints: ["tcp/127.0.0.1:9"] } }')
    conf = zenoh_config(parse("--config", str(f)))
    assert get(conf, "mode") == "peer" and get(conf, "connect/endpoints") == ["tcp/127.0.0.1:9"]


def test_a_connect_timeout_and_overrides_go_last(tmp_path):
    f = tmp_path / "c.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:9"], timeout_ms: 60000 } }')
    conf = zenoh_config(mode="client", connect=["tcp/127.0.0.1:7"], zenoh_config=str(f), connect_timeout_ms=0,
                        overrides={"transport/auth/usrpwd/user": "world-w0", "connect/endpoints": ["tcp/127.0.0.1:8"]})
    assert get(conf, "connect/timeout_ms") == 0
    assert get(conf, "transport/auth/usrpwd/user") == "world-w0"
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:8"]


def test_keywords_stand_for_flags_and_a_wrong_one_is_refused():
    conf = zenoh_config(mode="client", connect=["tcp/127.0.0.1:9"])
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:9"] and get(conf, "listen/endpoints") == []
    with pytest.raises(TypeError):
        zenoh_config(endpoints=["tcp/127.0.0.1:9"])


def test_lowlatency_sets_zenohs_transport_and_carries_messages():
    import zenoh

    from slearn.services.common.cluster import free_port

    assert get(zenoh_config(parse()), "transport/unicast/lowlatency") is False
    conf = zenoh_config(parse("--lowlatency"))
    assert get(conf, "transport/unicast/lowlatency") is True and get(conf, "transport/unicast/qos/enabled") is False
    # A router and a client on it, both on the low-latency transport: a put arrives.
    ep = f"tcp/127.0.0.1:{free_port()}"
    got = []
    with zenoh.open(zenoh_config(parse("--lowlatency", "--mode", "router", "-l", ep))) as router, \
            zenoh.open(zenoh_config(parse("--lowlatency", "-e", ep))) as client:
        sub = router.declare_subscriber("slearn/test/ll", lambda s: got.append(s.payload.to_bytes()))
        until_received(lambda m: client.put("slearn/test/ll", m), got, b"hop")
        sub.undeclare()


def test_of_two_peers_only_one_dials_so_low_latency_peers_link():
    """Two peers that dial each other at once lost both links on the low-latency transport
    (4 starts of 21), and then nothing passed between them; without a config file a
    peer leaves the dialling to the peer with the greater zenoh id. Router and two
    low-latency peers, a few times over: every put from one reaches the other."""
    import zenoh

    from slearn.services.common.cluster import free_port
    from slearn.services.common.zenoh_config import PEER_AUTOCONNECT

    assert get(zenoh_config(parse("--mode", "peer")), "scouting/gossip/autoconnect_strategy") == PEER_AUTOCONNECT
    for _ in range(5):
        ep = f"tcp/127.0.0.1:{free_port()}"
        got = []
        with zenoh.open(zenoh_config(parse("--lowlatency", "--mode", "router", "-l", ep))), \
                zenoh.open(zenoh_config(parse("--lowlatency", "--mode", "peer", "-e", ep))) as a:
            sub = a.declare_subscriber("slearn/test/peers", lambda s: got.append(s.payload.to_bytes()))
            with zenoh.open(zenoh_config(parse("--lowlatency", "--mode", "peer", "-e", ep))) as b:
                until_received(lambda m: b.put("slearn/test/peers", m), got, b"first")
                time.sleep(0.3)  # the peers' own link is up by now, or lost
                b.put("slearn/test/peers", b"later")
                wait_for(lambda: b"later" in got, 5, what="a put after the peers linked")  # else the link was lost
            sub.undeclare()
