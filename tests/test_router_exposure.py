"""`slearn router` warns at start when it listens beyond loopback and lets in whoever
connects there, or lets them do anything. Checked on the configs that `slearn router
--config FILE --listen ...` builds (the real parser and config code); a router started on
loopback (tests/test_deploy_files.py) prints no warning. No test binds beyond loopback."""

from __future__ import annotations

import pytest

from _zenoh_harness import ZENOH
from slearn.services import cli
from slearn.services.router.router import exposure, router_config


def router_conf(*argv: str):
    return router_config(cli.build_parser(["router", *argv]).parse_args(["router", *argv]))


LOCAL, ACL, MTLS = (str(ZENOH / f) for f in ("router-local.json5", "acl/router-acl.json5", "acl/router-mtls-acl.json5"))


@pytest.mark.parametrize("argv", [
    (),  # the embedded default: tcp/127.0.0.1:7447
    ("--config", LOCAL),
    ("--config", LOCAL, "--listen", "tcp/[::1]:7447", "--listen", "tcp/localhost:7448"),
    ("--listen", "unixsock-stream//tmp/slearn.sock"),
    ("--config", ACL),  # beyond loopback, but passwords and the ACL
    ("--config", MTLS),  # beyond loopback, but client certificates and the ACL
])
def test_no_warning_on_loopback_or_with_authentication_and_the_acl(argv):
    assert exposure(router_conf(*argv)) is None


@pytest.mark.parametrize("argv", [
    ("--config", LOCAL, "--listen", "tcp/0.0.0.0:7447"),
    ("--listen", "tcp/[::]:7447"),
    ("--listen", "tcp/127.0.0.1:7447", "--listen", "tcp/10.0.0.5:7447"),
    ("--listen", "tcp/router.example.org:7447"),  # a host name: reachable from wherever it resolves
])
def test_an_open_router_beyond_loopback_is_warned_about(argv):
    warning = exposure(router_conf(*argv))
    assert warning and "WITHOUT authentication" in warning and argv[-1] in warning


def test_authentication_without_the_acl_is_warned_about(tmp_path):
    import zenoh

    conf = zenoh.Config.from_file(MTLS)
    conf.insert_json5("access_control/enabled", "false")
    (tmp_path / "mtls-only.json5").write_text(str(conf))
    warning = exposure(router_conf("--config", str(tmp_path / "mtls-only.json5")))
    assert warning and "WITHOUT the ACL" in warning
    # mTLS covers TLS links only: a plain-TCP listener beside it lets anyone in.
    conf.insert_json5("transport/link/protocols", '["tls", "tcp"]')
    (tmp_path / "mixed.json5").write_text(str(conf))
    warning = exposure(router_conf("--config", str(tmp_path / "mixed.json5"), "--listen", "tls/0.0.0.0:7447",
                                   "--listen", "tcp/0.0.0.0:7448"))
    assert warning and "tcp/0.0.0.0:7448" in warning and "tls/0.0.0.0:7447" not in warning
