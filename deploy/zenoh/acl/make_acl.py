#!/usr/bin/env python3
"""The slearn ACL: who may put, subscribe, query, answer and hold liveliness on which key.

Zenoh's access control has no templates ("world X may write world/X/state"), so the rules
are written out per identity, from the key constants of ``shared/keys.py``, by this
script. It makes

- ``router-acl.json5`` (TLS + user/password + ACL, one router: the default deployment)
  and ``router-mtls-acl.json5`` (mTLS + ACL, a router or a network of routers), both
  committed and both generated, and the access matrix that opens docs/security.md
  (``acl_matrix.py``, from the same rules): ``make_acl.py write`` rewrites all three,
  ``make_acl.py check`` fails when they differ from what the script makes (the tests run it);
- the secrets of a deployment, never committed: ``make_acl.py secrets OUT`` writes
  certificates (``OUT/tls``, by make-certs.sh), passwords (``OUT/auth/users.txt`` for the
  router and one client config ``OUT/auth/<identity>.json5`` per identity) and
  ``OUT/kubernetes.yaml`` (one Secret per identity); deploy/compose.yaml mounts
  ``deploy/secrets`` the same way, one file per service;
- ``make_acl.py print`` prints the ``access_control`` section for other namespaces or
  world ids (``--namespace expA --namespace expB --worlds w0,w1``).

Identities (a username with user/password, the certificate CN with mTLS; the same name
for both): ``engine-<id>``, ``planner-<id>``, ``world-<id>``, ``client`` (read only:
`slearn status`, `slearn query`), ``operator`` (sets the planners' goals); outside the
``default`` namespace they are prefixed ``<namespace>.``. Router links are certificate-only
identities: ``router-link`` (what a router shows when it connects to another) and
``router`` (the server certificate, seen by the router that opened the link).
docs/security.md lists what each may do.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
sys.path.insert(0, str(HERE))

import acl_matrix  # noqa: E402
import provision  # noqa: E402
from provision import write_secrets  # noqa: E402,F401 (the tests use it)

from slearn.shared import keys as K  # noqa: E402

DEFAULT_WORLDS = tuple(f"w{i}" for i in range(8))
DEFAULT_PLANNERS = ("p0",)
DEFAULT_ENGINES = (K.DEFAULT_ENGINE,)
# Router links authenticate by certificate only: no password is ever made for these.
ROUTER_LINK = "router-link"
ROUTER_SERVER = "router"
ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]
IN, OUT = ["ingress"], ["egress"]


def username(ns: str, role: str, id: str | None = None) -> str:
    name = role if id is None else f"{role}-{K.check_id(id)}"
    return name if ns == K.DEFAULT_NAMESPACE else f"{K.check_id(ns, 'namespace')}.{name}"


class _Acl:
    """Collects rules per identity; ``section()`` is zenoh's ``access_control`` map."""

    def __init__(self):
        self.rules: list[dict] = []
        self.grants: dict[str, list[str]] = {}
        self.cert_names: dict[str, list[str]] = {}

    def allow(self, who: str, what: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> None:
        rid = f"{who}/{what}"
        self.rules.append({"id": rid, "messages": messages, "flows": flows, "permission": "allow",
                           "key_exprs": list(dict.fromkeys(key_exprs))})
        self.grants.setdefault(who, []).append(rid)

    def certificate_only(self, who: str, common_names: list[str]) -> None:
        """``who`` is known by these certificate CNs and by no user name."""
        self.cert_names[who] = common_names

    def section(self) -> dict:
        subjects, policies = [], []
        for who, rules in self.grants.items():
            if who in self.cert_names:
                ids = [f"{cn}#cert" for cn in self.cert_names[who]]
                subjects += [{"id": f"{cn}#cert", "cert_common_names": [cn]} for cn in self.cert_names[who]]
            else:
                ids = [f"{who}#user", f"{who}#cert"]
                subjects.append({"id": f"{who}#user", "usernames": [who]})
                subjects.append({"id": f"{who}#cert", "cert_common_names": [who]})
            policies.append({"id": who, "rules": rules, "subjects": ids})
        return {"enabled": True, "default_permission": "deny", "rules": self.rules,
                "subjects": subjects, "policies": policies}


def access_control(namespaces=(K.DEFAULT_NAMESPACE,), engines=DEFAULT_ENGINES, planners=DEFAULT_PLANNERS,
                   worlds=DEFAULT_WORLDS) -> dict:
    """The ``access_control`` section: deny by default, then exactly what each role needs.

    Ingress rules say what an identity may send into the router; egress rules what the
    router may pass on to it. A publisher (or querier) only sends when it learns that a
    matching subscriber (queryable) exists, so each sender also gets the egress
    ``declare_*`` of the keys it sends on.
    """
    acl = _Acl()
    for ns in namespaces:
        k = lambda topic, id="*": K.key(ns, topic, id)  # noqa: E731
        for w in worlds:
            me = username(ns, "world", w)
            acl.allow(me, "publish-state", ["put"], IN, [k(K.WORLD_STATE, w)])
            acl.allow(me, "subscribe-commands", ["declare_subscriber"], IN, [k(K.WORLD_COMMAND, w), k(K.WORLD_RESET, w)])
            acl.allow(me, "receive-commands", ["put"], OUT, [k(K.WORLD_COMMAND, w), k(K.WORLD_RESET, w)])
            acl.allow(me, "serve-info", ["declare_queryable", "reply"], IN, [k(K.WORLD_INFO, w)])
            acl.allow(me, "asked-info", ["query"], OUT, [k(K.WORLD_INFO, w)])
            acl.allow(me, "alive", ["liveliness_token"], IN, [k(K.WORLD_ALIVE, w)])
            acl.allow(me, "state-subscribers", ["declare_subscriber"], OUT, [k(K.WORLD_STATE, w), k(K.WORLD_STATE)])
        engine_reads = [k(t, e) for e in engines for t in (K.ENGINE_INGEST, K.ENGINE_SNAPSHOT, K.ENGINE_SINCE,
                                                            K.ENGINE_STATS, K.ENGINE_MATCH)]
        for p in planners:
            me = username(ns, "planner", p)
            subs = [k(K.WORLD_STATE), *(k(t, e) for e in engines for t in (K.ENGINE_CHANGES, K.ENGINE_CURRICULUM)),
                    k(K.PLANNER_GOALS, p)]
            pubs = [k(K.WORLD_COMMAND), k(K.WORLD_RESET), k(K.PLANNER_PROGRESS, p)]
            asks = [k(K.WORLD_INFO), *engine_reads]
            watches = [k(K.WORLD_ALIVE), *(k(K.ENGINE_ALIVE, e) for e in engines)]
            acl.allow(me, "subscribe", ["declare_subscriber"], IN, subs)
            acl.allow(me, "receive", ["put"], OUT, subs)
            acl.allow(me, "publish", ["put"], IN, pubs)
            acl.allow(me, "subscribers", ["declare_subscriber"], OUT, [*pubs, k(K.PLANNER_PROGRESS)])
            acl.allow(me, "query", ["query"], IN, asks)
            acl.allow(me, "answers", ["reply", "declare_queryable"], OUT, asks)
            acl.allow(me, "serve-stats", ["declare_queryable", "reply"], IN, [k(K.PLANNER_STATS, p)])
            acl.allow(me, "asked-stats", ["query"], OUT, [k(K.PLANNER_STATS, p)])
            acl.allow(me, "alive", ["liveliness_token"], IN, [k(K.PLANNER_ALIVE, p)])
            acl.allow(me, "watch", ["declare_liveliness_subscriber", "liveliness_query"], IN, watches)
            acl.allow(me, "watched", ["liveliness_token"], OUT, watches)
        for e in engines:
            me = username(ns, "engine", e)
            served = [k(t, e) for t in (K.ENGINE_INGEST, K.ENGINE_MATCH, K.ENGINE_STATS, K.ENGINE_SNAPSHOT, K.ENGINE_SINCE)]
            acl.allow(me, "serve", ["declare_queryable", "reply"], IN, served)
            acl.allow(me, "asked", ["query"], OUT, served)
            acl.allow(me, "publish-changes", ["put"], IN, [k(K.ENGINE_CHANGES, e), k(K.ENGINE_CURRICULUM, e)])
            acl.allow(me, "changes-subscribers", ["declare_subscriber"], OUT, [k(K.ENGINE_CHANGES, e), k(K.ENGINE_CHANGES),
                                                                              k(K.ENGINE_CURRICULUM, e),
                                                                              k(K.ENGINE_CURRICULUM)])
            acl.allow(me, "alive", ["liveliness_token"], IN, [k(K.ENGINE_ALIVE, e)])
        me = username(ns, "client")
        # `slearn status` and `slearn query` read everything and change nothing: no
        # engine/<id>/ingest, no goals, no puts at all.
        asks = [k(K.ENGINE_MATCH), k(K.ENGINE_STATS), k(K.ENGINE_SNAPSHOT), k(K.ENGINE_SINCE),
                k(K.PLANNER_STATS), k(K.WORLD_INFO)]
        subs = [k(K.PLANNER_PROGRESS), k(K.ENGINE_CHANGES), k(K.ENGINE_CURRICULUM)]
        watches = [k(K.WORLD_ALIVE), k(K.PLANNER_ALIVE), k(K.ENGINE_ALIVE), f"{K.ROOT}/{ns}/*/*/alive"]
        acl.allow(me, "query", ["query"], IN, asks)
        acl.allow(me, "answers", ["reply", "declare_queryable"], OUT, asks)
        acl.allow(me, "subscribe", ["declare_subscriber"], IN, subs)
        acl.allow(me, "receive", ["put"], OUT, subs)
        acl.allow(me, "watch", ["declare_liveliness_subscriber", "liveliness_query"], IN, watches)
        acl.allow(me, "watched", ["liveliness_token"], OUT, watches)
        # Goals steer what every planner learns next: an identity of their own, nothing else.
        me = username(ns, "operator")
        acl.allow(me, "publish-goals", ["put"], IN, [k(K.PLANNER_GOALS)])
        acl.allow(me, "goals-subscribers", ["declare_subscriber"], OUT, [k(K.PLANNER_GOALS)])
    # Routers of one network forward each other's traffic; each router's ACL has already
    # checked it where it entered the network. The connecting router shows its link
    # certificate (client use only); the one it connected to is seen by its server
    # certificate (server use only), so neither certificate can log in as a process.
    acl.allow(ROUTER_LINK, "route", ALL_MESSAGES, ["ingress", "egress"], [f"{K.ROOT}/**"])
    acl.certificate_only(ROUTER_LINK, [ROUTER_LINK, ROUTER_SERVER])
    return acl.section()


def identities(namespaces=(K.DEFAULT_NAMESPACE,), engines=DEFAULT_ENGINES, planners=DEFAULT_PLANNERS,
               worlds=DEFAULT_WORLDS) -> list[str]:
    """The identities that log in with a password (every one but the router links)."""
    return users_of(access_control(namespaces, engines, planners, worlds))


def users_of(section: dict) -> list[str]:
    return [p["id"] for p in section["policies"] if p["id"] != ROUTER_LINK]


# -- the committed router configs ---------------------------------------------------------

# What both router configs share: the per-message size limits and the TLS listener.
_ROUTER_COMMON = """\
  // Per-message size limits, enforced here before a message goes any further: the same
  // numbers as shared/schemas.py Limit, which every service checks again on arrival
  // (docs/security.md). A bigger message is dropped at the router.
  low_pass_filter: [
    { id: "state", messages: ["put"], flows: ["ingress"], key_exprs: ["slearn/*/world/*/state"], size_limit: 65536 },
    { id: "command", messages: ["put"], flows: ["ingress"], key_exprs: ["slearn/*/world/*/command"], size_limit: 4096 },
    { id: "reset", messages: ["put"], flows: ["ingress"], key_exprs: ["slearn/*/world/*/reset"], size_limit: 16384 },
    { id: "goals", messages: ["put"], flows: ["ingress"], key_exprs: ["slearn/*/planner/*/goals"], size_limit: 262144 },
    { id: "episode", messages: ["query"], flows: ["ingress"], key_exprs: ["slearn/*/engine/*/ingest"], size_limit: 4194304 },
    { id: "match", messages: ["query"], flows: ["ingress"], key_exprs: ["slearn/*/engine/*/match"], size_limit: 262144 },
    { id: "query", messages: ["query"], flows: ["ingress"], size_limit: 16384,
      key_exprs: ["slearn/*/engine/*/stats", "slearn/*/engine/*/snapshot", "slearn/*/engine/*/since",
                  "slearn/*/planner/*/stats", "slearn/*/world/*/info"] },
    { id: "changes", messages: ["put"], flows: ["ingress"], key_exprs: ["slearn/*/engine/*/changes"], size_limit: 16777216 },
    { id: "curriculum", messages: ["put"], flows: ["ingress"], key_exprs: ["slearn/*/engine/*/curriculum"], size_limit: 4096 },
  ],

  transport: {
    unicast: { max_sessions: 1000, max_links: 1, accept_timeout: 10000 },
    link: {
      protocols: ["tls"],
      rx: { max_message_size: 100663296 },
      tls: {
        root_ca_certificate: "/etc/slearn/tls/ca.pem",
        listen_certificate: "/etc/slearn/tls/router.pem",
        listen_private_key: "/etc/slearn/tls/router-key.pem",
"""

_ROUTER_HEAD = {
    "router-acl.json5": """\
// GENERATED by deploy/zenoh/acl/make_acl.py (`make_acl.py write`); edit the script, not this.
//
// The slearn router of the default deployment (deploy/compose.yaml, deploy/k8s): TLS,
// user/password authentication and the ACL, one router that every process reaches over
// TLS (checking the router's certificate) and logs in to with its identity's password. A
// process without credentials, with a wrong password or over plain TCP is refused; a
// logged-in process may only do what the ACL below grants its identity (docs/security.md).
// Router networks need router-mtls-acl.json5 instead: user/password authenticates only
// the side that connects.
//
//     zenohd -c deploy/zenoh/acl/router-acl.json5
//     slearn router --config deploy/zenoh/acl/router-acl.json5
//
// /etc/slearn/tls (ca.pem, router.pem, router-key.pem) and /etc/slearn/auth/users.txt:
// from `make_acl.py secrets OUT`, which also writes each identity's client config.
{
  mode: "router",
  listen: { endpoints: ["tls/0.0.0.0:7447"] },
  connect: { endpoints: [], timeout_ms: -1, exit_on_failure: false },
  scouting: { multicast: { enabled: false }, gossip: { enabled: true } },
@COMMON@        enable_mtls: false,
        verify_name_on_connect: true,
      },
    },
    auth: {
      usrpwd: {
        // One `user:password` line per identity.
        dictionary_file: "/etc/slearn/auth/users.txt",
      },
    },
  },
  adminspace: { enabled: false },
""",
    "router-mtls-acl.json5": """\
// GENERATED by deploy/zenoh/acl/make_acl.py (`make_acl.py write`); edit the script, not this.
//
// The slearn router with mutual TLS and the ACL: every process shows a certificate signed
// by the slearn CA, and its common name (CN) is its identity in the ACL below. mTLS only
// authenticates (any certificate of the CA gets in); the ACL is what authorises, so never
// run mTLS without it. Routers of a network connect to each other with their link
// certificate (CN "router-link", client use only) and are seen by their server
// certificate (CN "router", server use only), so each end of a router link knows the
// other; this is the config for more than one router.
//
//     zenohd -c deploy/zenoh/acl/router-mtls-acl.json5
//     slearn router --config deploy/zenoh/acl/router-mtls-acl.json5
//
// /etc/slearn/tls: from `make_acl.py secrets OUT` (OUT/tls: one certificate per
// identity; each process mounts its own as client.pem, see deploy/zenoh/tls/client-mtls.json5).
{
  mode: "router",
  listen: { endpoints: ["tls/0.0.0.0:7447"] },
  // Other routers, e.g. "tls/router-b.example.org:7447".
  connect: { endpoints: [], timeout_ms: -1, exit_on_failure: false },
  scouting: { multicast: { enabled: false }, gossip: { enabled: true } },
@COMMON@        enable_mtls: true,
        // What this router shows when it connects to another router.
        connect_certificate: "/etc/slearn/tls/router-link.pem",
        connect_private_key: "/etc/slearn/tls/router-link-key.pem",
        verify_name_on_connect: true,
        close_link_on_expiration: true,
      },
    },
  },
  adminspace: { enabled: false },
""",
}
ROUTER_FILES = tuple(_ROUTER_HEAD)


def render_router(name: str, section: dict | None = None) -> str:
    """The text of one committed router config (``name`` in ROUTER_FILES)."""
    section = access_control() if section is None else section
    one = lambda x: json.dumps(x, separators=(", ", ": "))  # noqa: E731
    lines = [f"    enabled: {one(section['enabled'])},", f"    default_permission: {one(section['default_permission'])},"]
    for part in ("rules", "subjects", "policies"):
        lines += [f"    {part}: [", *(f"      {one(item)}," for item in section[part]), "    ],"]
    return (_ROUTER_HEAD[name].replace("@COMMON@", _ROUTER_COMMON)
            + "  // Deny by default; docs/security.md explains each rule. Regenerate for other\n"
            + "  // namespaces or world ids: make_acl.py write --namespace ... --worlds ...\n"
            + "  access_control: {\n" + "\n".join(lines) + "\n  },\n}\n")


# -- what `write` generates and `check` compares -------------------------------------------

SECURITY_DOC = REPO / "docs" / "security.md"


def generated(section: dict | None = None) -> dict[Path, str]:
    """Every committed file this script makes, with the text it should hold."""
    section = access_control() if section is None else section
    out = {HERE / n: render_router(n, section) for n in ROUTER_FILES}
    out[SECURITY_DOC] = acl_matrix.with_matrix(SECURITY_DOC.read_text(), access_control())
    return out


def _options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--namespace", action="append", help="namespace (repeatable; default: default)")
    p.add_argument("--engines", default=",".join(DEFAULT_ENGINES), help="engine ids (default: main)")
    p.add_argument("--planners", default=",".join(DEFAULT_PLANNERS), help="planner ids (default: p0)")
    p.add_argument("--worlds", default=",".join(DEFAULT_WORLDS), help="world ids (default: w0..w7)")


def _scope(args) -> dict:
    split = lambda s: [x for x in s.split(",") if x]  # noqa: E731
    return {"namespaces": args.namespace or [K.DEFAULT_NAMESPACE], "engines": split(args.engines),
            "planners": split(args.planners), "worlds": split(args.worlds)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    for name, help_ in (("write", "rewrite the committed router configs and the matrix of docs/security.md"),
                        ("check", "exit 1 if the committed files are not what the script makes"),
                        ("print", "print the access_control section as JSON"),
                        ("secrets", "write the certificates, passwords and Kubernetes Secrets of a deployment into OUT")):
        p = sub.add_parser(name, help=help_)
        if name == "secrets":
            p.add_argument("out", help="folder for the secrets (created, mode 0700), e.g. deploy/secrets")
            p.add_argument("--router-names", default=",".join(provision.ROUTER_NAMES),
                           help="DNS names and addresses the router's certificate is valid for "
                                f"(default: {','.join(provision.ROUTER_NAMES)})")
        if name != "check":
            _options(p)
    args = parser.parse_args(argv)
    if args.cmd == "check":
        stale = [path for path, text in generated().items() if path.read_text() != text]
        for path in stale:
            print(f"{path} is stale: run make_acl.py write", file=sys.stderr)
        return 1 if stale else 0
    section = access_control(**_scope(args))
    if args.cmd == "print":
        print(json.dumps(section, indent=2))
    elif args.cmd == "write":
        for path, text in generated(section).items():
            path.write_text(text)
            print(f"wrote {path}")
    else:
        users = users_of(section)
        provision.provision(args.out, users, [n for n in args.router_names.split(",") if n])
        print(f"wrote {args.out}: tls/ (move tls/ca-key.pem offline), auth/users.txt, {len(users)} client configs "
              f"in auth/ ({', '.join(users)}) and kubernetes.yaml")
    return 0


if __name__ == "__main__":
    sys.exit(main())
