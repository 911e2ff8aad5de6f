"""deploy/: every file parses, and what it names (commands, flags, ports, paths, hosts)
matches the CLI and the zenoh configs. No docker engine or cluster runs here, so the
Dockerfile, the compose file and the Kubernetes manifests are checked by parsing only
(tests/test_deploy_secrets.py checks who mounts which secret); the zenoh configs are also
run: the embedded router starts from deploy/zenoh/router-local.json5 and services connect
with deploy/zenoh/client-local.json5, one router or two.
"""

from __future__ import annotations

import importlib.util
import json
import re
import shlex
from pathlib import Path

import pytest
import zenoh

from _zenoh_harness import DEPLOY, REPO, ZENOH, client_conf, free_port, router, until_received, wait_for
from slearn.services import cli
from slearn.services.router import router as router_service
from slearn.shared import keys

IMAGE_ZENOH = "/etc/slearn/zenoh/"
ROUTER_PORT = 7447


# -- a YAML reader for the subset the deploy files use ----------------------------------
# (PyYAML is not a dependency; where it is installed, the two must agree.)


def _strip_comment(line: str) -> str:
    quote = None
    for i, c in enumerate(line):
        if quote:
            if c == "\\" and quote == '"':
                continue
            if c == quote:
                quote = None
        elif c in "'\"":
            quote = c
        elif c == "#" and (i == 0 or line[i - 1] in " \t"):
            return line[:i].rstrip()
    return line.rstrip()


def _flow(text: str):
    """A flow collection: JSON, plus bare words and `key: value` pairs as the files write them."""
    out, i = [], 0
    while i < len(text):
        c = text[i]
        if c in "[]{},:":
            out.append(c)
            i += 1
        elif c in " \t":
            i += 1
        elif c in "\"'":
            j = text.index(c, i + 1)
            while c == '"' and text[j - 1] == "\\":
                j = text.index(c, j + 1)
            out.append(json.dumps(json.loads(text[i:j + 1]) if c == '"' else text[i + 1:j]))
            i = j + 1
        else:
            m = re.match(r"[^,\[\]{}]+?(?=\s*(?:[,\]}]|:\s|$))", text[i:])
            word = m.group(0).strip()
            out.append(json.dumps(_scalar(word)))
            i += len(m.group(0))
    return json.loads("".join(out))


def _scalar(text: str):
    if text.startswith('"'):
        return json.loads(text)
    if text.startswith("'"):
        return text[1:-1].replace("''", "'")
    if text[:1] in "[{":
        return _flow(text)
    if text in ("true", "false"):
        return text == "true"
    if text in ("null", "~", ""):
        return None
    if re.fullmatch(r"-?(0|[1-9][0-9]*)", text):
        return int(text)
    if re.fullmatch(r"0[0-7]+", text):
        raise ValueError(f"{text}: octal-looking numbers read differently in YAML 1.1 and 1.2")
    return text


def _lines(text: str) -> list[tuple[int, str]]:
    out, pending = [], None
    for raw in text.splitlines():
        line = _strip_comment(raw)
        if pending is not None:  # a flow collection spread over several lines
            pending = (pending[0], pending[1] + " " + line.strip())
            if _balanced(pending[1]):
                out.append(pending)
                pending = None
            continue
        if not line.strip():
            continue
        if "\t" in line[: len(line) - len(line.lstrip())]:
            raise ValueError("tabs in indentation")
        item = (len(line) - len(line.lstrip()), line.strip())
        if _balanced(item[1]):
            out.append(item)
        else:
            pending = item
    if pending is not None:
        raise ValueError(f"unclosed flow collection: {pending[1]}")
    return out


def _balanced(s: str) -> bool:
    depth, quote = 0, None
    for c in s:
        if quote:
            quote = None if c == quote else quote
        elif c in "'\"":
            quote = c
        elif c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
    return depth == 0


def _split_key(content: str):
    m = re.match(r'^("(?:[^"\\]|\\.)*"|\'[^\']*\'|[^\s"\'\[{][^:]*?)\s*:(?:\s+(.*)|$)', content)
    if not m:
        return None
    return _scalar(m.group(1)), (m.group(2) or "").strip()


def _block(lines, i, indent):
    if lines[i][1].startswith("- ") or lines[i][1] == "-":
        return _seq(lines, i, indent)
    return _map(lines, i, indent)


def _seq(lines, i, indent):
    out = []
    while i < len(lines) and lines[i][0] == indent and (lines[i][1].startswith("- ") or lines[i][1] == "-"):
        rest = lines[i][1][1:].strip()
        if not rest:
            value, i = _block(lines, i + 1, lines[i + 1][0])
        elif _split_key(rest) and rest[:1] not in "[{\"'":
            sub = indent + 2 + (len(lines[i][1]) - 2 - len(lines[i][1][2:].lstrip()))
            lines[i] = (sub, rest)
            value, i = _map(lines, i, sub)
            out.append(value)
            continue
        else:
            value, i = _scalar(rest), i + 1
        out.append(value)
    return out, i


def _map(lines, i, indent):
    out = {}
    while i < len(lines) and lines[i][0] == indent and not lines[i][1].startswith("- "):
        kv = _split_key(lines[i][1])
        if kv is None:
            raise ValueError(f"not a `key: value` line: {lines[i][1]}")
        key, rest = kv
        if rest in ("|", ">", "|-", ">-"):
            raise ValueError("block scalars are not used in deploy files")
        if key in out:
            raise ValueError(f"duplicate key {key!r}")
        i += 1
        if rest:
            out[key] = _scalar(rest)
        elif i < len(lines) and (lines[i][0] > indent or (lines[i][0] == indent and lines[i][1].startswith("- "))):
            out[key], i = _block(lines, i, lines[i][0])
        else:
            out[key] = None
    return out, i


def load_yaml(path: Path) -> list:
    docs = []
    for text in re.split(r"^---\s*$", path.read_text(), flags=re.M):
        lines = _lines(text)
        if lines:
            value, end = _block(lines, 0, lines[0][0])
            if end != len(lines):
                raise ValueError(f"{path}: cannot read line {lines[end][1]!r}")
            docs.append(value)
    try:
        import yaml
    except ImportError:
        return docs
    assert docs == [d for d in yaml.safe_load_all(path.read_text()) if d is not None], f"{path}: readers disagree"
    return docs


# -- what every file is checked against --------------------------------------------------


def zenoh_json(path: Path, key: str):
    return json.loads(zenoh.Config.from_file(str(path)).get_json(key))


def endpoint_port(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


def make_acl():
    spec = importlib.util.spec_from_file_location("make_acl", ZENOH / "acl" / "make_acl.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def slearn_args(argv: list[str]):
    """argv (after ``slearn``) parsed by the real CLI parser, as the container would run it."""
    parser = cli.build_parser(argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit:
        pytest.fail(f"`slearn {' '.join(argv)}` is not a valid slearn command line")
    if getattr(args, "zenoh_config", None):
        assert image_file(args.zenoh_config).is_file(), f"{args.zenoh_config} is not in the image"
    if getattr(args, "id", None):
        keys.check_id(args.id)
    return args


def image_file(path: str) -> Path:
    """Where a path inside the image comes from in the repository (see deploy/Dockerfile)."""
    if path.startswith(IMAGE_ZENOH):
        return ZENOH / path[len(IMAGE_ZENOH):]
    m = re.fullmatch(r"/etc/slearn/auth/(.+)\.json5", path)
    if m:  # make_acl.py secrets: one client config per identity, from client-acl.json5
        assert m.group(1) in make_acl().identities(), f"{path}: no such identity"
        return ZENOH / "acl" / "client-acl.json5"
    raise AssertionError(f"{path}: not a file the image or its secrets provide")


def container_argv(entrypoint: list[str] | None, command: list[str] | None, env: dict[str, str]) -> list[str]:
    """The slearn argv of a container: its args, or the `slearn ...` inside `sh -c`."""
    argv = [*(entrypoint or []), *(command or [])]
    if argv[:2] == ["sh", "-c"]:
        script = argv[2].replace("$$", "$")
        for pattern, value in env.items():
            script = script.replace(pattern, value)
        while m := re.match(r"^\s*(\w+)=([^;\s]*)\s*;", script):  # `i=...;` before exec
            script = re.sub(rf"\$\{{?{m.group(1)}\b\}}?", m.group(2), script[m.end():])
        words = shlex.split(script)
        assert words[:2] == ["exec", "slearn"], f"not an `exec slearn ...` script: {argv[2]}"
        return words[2:]
    argv = [re.sub(r"\$\((\w+)\)", lambda m: env[m.group(1)], a) for a in argv]
    return argv[1:] if argv[:1] == ["slearn"] else argv


# -- the zenoh configs -------------------------------------------------------------------


def test_zenoh_configs_parse_and_agree_on_mode_port_and_transport():
    files = sorted(ZENOH.rglob("*.json5"))
    assert {f.relative_to(ZENOH).as_posix() for f in files} == {
        "router-local.json5", "client-local.json5", "tls/client-tls.json5", "tls/client-mtls.json5",
        "acl/router-acl.json5", "acl/router-mtls-acl.json5", "acl/client-acl.json5"}
    for f in files:
        mode = zenoh_json(f, "mode")
        assert zenoh_json(f, "scouting/multicast/enabled") is False, f
        tls = zenoh_json(f, "transport/link/tls")
        secure = f.parent.name in ("tls", "acl")
        # The open configs are for one trusted machine: loopback only. Everything that
        # reaches beyond it is TLS, and its routers authenticate and apply the ACL.
        endpoint = f"tls/{{}}:{ROUTER_PORT}" if secure else f"tcp/127.0.0.1:{ROUTER_PORT}"
        if mode == "router":
            (listen,) = zenoh_json(f, "listen/endpoints")
            assert listen == endpoint.format("0.0.0.0"), f
            assert router_service.exposure(zenoh.Config.from_file(str(f))) is None, f"{f} is open beyond loopback"
        else:
            assert mode == "client", f
            (connect,) = zenoh_json(f, "connect/endpoints")
            assert connect == endpoint.format("router"), f  # `router`: the compose / k8s service
            assert zenoh_json(f, "listen/endpoints") == [], f
        if secure:
            assert zenoh_json(f, "transport/link/protocols") == ["tls"], f"{f} must refuse plain TCP"
            assert tls["root_ca_certificate"] == "/etc/slearn/tls/ca.pem", f
            assert tls["verify_name_on_connect"] is True, f
            if mode == "router":
                assert (tls["listen_certificate"], tls["listen_private_key"]) == (
                    "/etc/slearn/tls/router.pem", "/etc/slearn/tls/router-key.pem"), f
            mtls = "mtls" in f.name
            assert bool(tls["enable_mtls"]) is mtls, f
            if mtls:
                # A router connects to other routers with its link certificate, never its
                # server one (make-certs.sh issues each for one use only).
                own = "router-link" if mode == "router" else "client"
                assert (tls["connect_certificate"], tls["connect_private_key"]) == (
                    f"/etc/slearn/tls/{own}.pem", f"/etc/slearn/tls/{own}-key.pem"), f
        else:
            assert zenoh_json(f, "transport/link/protocols") is None, f
        acl = zenoh_json(f, "access_control")
        if f.name.startswith("router") and f.parent.name == "acl":
            assert acl["enabled"] is True and acl["default_permission"] == "deny", f
        else:
            assert acl["enabled"] is False, f
    assert zenoh_json(ZENOH / "acl" / "router-acl.json5", "transport/auth/usrpwd/dictionary_file") == \
        "/etc/slearn/auth/users.txt"


def test_acl_router_configs_are_what_make_acl_generates():
    acl = make_acl()
    assert acl.main(["check"]) == 0, "deploy/zenoh/acl is stale: run deploy/zenoh/acl/make_acl.py write"
    section = zenoh_json(ZENOH / "acl" / "router-acl.json5", "access_control")
    assert zenoh_json(ZENOH / "acl" / "router-mtls-acl.json5", "access_control") == section
    ids = [r["id"] for r in section["rules"]]
    assert len(ids) == len(set(ids))
    assert all(r["permission"] == "allow" for r in section["rules"])  # deny-by-default plus allows
    ingest = keys.key(keys.DEFAULT_NAMESPACE, keys.ENGINE_INGEST, keys.DEFAULT_ENGINE)
    writers = {r["id"].split("/")[0] for r in section["rules"]
               if ingest in r["key_exprs"] and "query" in r["messages"] and r["flows"] == ["ingress"]}
    assert writers == {"planner-p0"}, "only planners may send episodes to the engine"
    changes = keys.key(keys.DEFAULT_NAMESPACE, keys.ENGINE_CHANGES, keys.DEFAULT_ENGINE)
    publishers = {r["id"].split("/")[0] for r in section["rules"]
                  if changes in r["key_exprs"] and "put" in r["messages"] and r["flows"] == ["ingress"]}
    assert publishers == {"engine-main"}, "only the engine may publish library changes"
    goals = keys.key(keys.DEFAULT_NAMESPACE, keys.PLANNER_GOALS)
    setters = {r["id"].split("/")[0] for r in section["rules"]
               if goals in r["key_exprs"] and "put" in r["messages"] and r["flows"] == ["ingress"]}
    assert setters == {"operator"}, "only the operator identity may set the planners' goals"
    client_sends = {m for r in section["rules"] if r["id"].startswith("client/") and "ingress" in r["flows"]
                    for m in r["messages"]}
    assert client_sends <= {"query", "declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"}, \
        "the client identity (status, query) sends nothing but questions"
    # Router links: certificate only (no password can log in as a router), both CNs.
    (route,) = [p for p in section["policies"] if p["id"] == acl.ROUTER_LINK]
    subjects = {s["id"]: {k: v for k, v in s.items() if v is not None} for s in section["subjects"]}
    assert [subjects[s] for s in route["subjects"]] == [
        {"id": "router-link#cert", "cert_common_names": ["router-link"]}, {"id": "router#cert", "cert_common_names": ["router"]}]
    assert not any(set(s.get("usernames") or []) & {"router", "router-link"} for s in section["subjects"])


def test_embedded_router_runs_router_local_and_services_connect_with_client_local(tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    # Exactly the documented command line, the file unchanged: only the port is the test's.
    with router(tmp_path, ZENOH / "router-local.json5", ep) as r:
        assert "WARNING" not in r.log_text(), "a loopback router warned"
        client = ZENOH / "client-local.json5"
        with zenoh.open(client_conf(ep, client)) as a, zenoh.open(client_conf(ep, client)) as b:
            assert a.info.routers_zid() and a.info.routers_zid() == b.info.routers_zid()
            got = []
            b.declare_subscriber("slearn/test/world/w0/state", lambda s: got.append(s.payload.to_bytes()))
            until_received(lambda m: a.put("slearn/test/world/w0/state", m), got, b"state")


def test_two_routers_from_router_local_form_one_network(tmp_path):
    """Router B connects to router A; a world on A reaches a planner on B (across machines:
    the same under mTLS and the ACL, tests/test_security.py)."""
    pa, pb = free_port(), free_port()
    ea, eb = f"tcp/127.0.0.1:{pa}", f"tcp/127.0.0.1:{pb}"
    with router(tmp_path, ZENOH / "router-local.json5", ea, "router-a"), \
            router(tmp_path, ZENOH / "router-local.json5", eb, "router-b", "--connect", ea):
        client = ZENOH / "client-local.json5"
        with zenoh.open(client_conf(ea, client)) as world, zenoh.open(client_conf(eb, client)) as planner:
            assert world.info.routers_zid() != planner.info.routers_zid()
            got = []
            planner.declare_subscriber(keys.key("default", keys.WORLD_STATE), lambda s: got.append(s.payload.to_bytes()))
            until_received(lambda m: world.put(keys.key("default", keys.WORLD_STATE, "w0"), m), got, b"across routers")
            token = world.liveliness().declare_token(keys.key("default", keys.WORLD_ALIVE, "w0"))
            alive = lambda: [r.ok.key_expr for r in planner.liveliness().get(keys.key("default", keys.WORLD_ALIVE), timeout=2) if r.ok]  # noqa: E731
            wait_for(alive, 10, 0.1, "the world's liveliness token across routers")
            token.undeclare()



def test_a_client_with_client_local_comes_back_when_its_router_restarts(tmp_path):
    """A router can be restarted (upgraded, moved) without restarting the services on it."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    got = []
    first = router(tmp_path, ZENOH / "router-local.json5", ep, "router-1")
    try:
        with zenoh.open(client_conf(ep, ZENOH / "client-local.json5")) as service:
            service.declare_subscriber(keys.key("default", keys.WORLD_STATE), lambda s: got.append(s.payload.to_bytes()))
            with zenoh.open(client_conf(ep)) as other:
                until_received(lambda m: other.put(keys.key("default", keys.WORLD_STATE, "w0"), m), got, b"before")
            first.stop()
            with router(tmp_path, ZENOH / "router-local.json5", ep, "router-2"), zenoh.open(client_conf(ep)) as other:
                until_received(lambda m: other.put(keys.key("default", keys.WORLD_STATE, "w0"), m), got, b"after", 30)
    finally:
        first.stop()

# -- the image ---------------------------------------------------------------------------


def dockerfile_instructions(path: Path) -> list[tuple[str, str]]:
    text = re.sub(r"\\\n", " ", path.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            op, _, rest = line.partition(" ")
            out.append((op.upper(), rest.strip()))
    return out


def test_dockerfile_builds_from_the_repository_and_runs_slearn():
    ins = dockerfile_instructions(DEPLOY / "Dockerfile")
    ops = [op for op, _ in ins]
    assert set(ops) <= {"FROM", "RUN", "WORKDIR", "COPY", "ENV", "USER", "EXPOSE", "ENTRYPOINT", "CMD", "ARG", "LABEL"}
    froms = [rest for op, rest in ins if op == "FROM"]
    assert all(re.match(r"python:3\.1[1-9]-slim", f) for f in froms), froms  # pyproject: requires-python >= 3.11
    for op, rest in ins:
        if op == "COPY" and not rest.startswith("--from"):
            *srcs, _dest = rest.split()
            for s in srcs:
                assert (REPO / s).exists(), f"COPY {s}: not in the repository"
    copies = {tuple(rest.split()) for op, rest in ins if op == "COPY"}
    assert ("deploy/zenoh", IMAGE_ZENOH.rstrip("/")) in copies
    assert json.loads(dict((op, r) for op, r in ins)["ENTRYPOINT"]) == ["slearn"]
    assert [r for op, r in ins if op == "EXPOSE"] == [str(ROUTER_PORT)]
    user = [r for op, r in ins if op == "USER"][-1]
    assert not user.startswith(("root", "0")), "the services run as a non-root user"
    assert ops.index("USER") > max(i for i, op in enumerate(ops) if op == "RUN")
    # The build context is the repository: only what the image needs, never a key.
    ignore = (DEPLOY / "Dockerfile.dockerignore").read_text().splitlines()
    assert "**" in ignore and "deploy/zenoh/**/*.pem" in ignore and "deploy/secrets" in ignore
    assert not any((".venv" in l or "secrets" in l) and l.startswith("!") for l in ignore)
    for op, rest in ins:  # everything the image copies is let into the context
        if op == "COPY" and not rest.startswith("--from"):
            for src in rest.split()[:-1]:
                assert f"!{src}" in ignore or f"!{src}/**" in ignore, f"{src} is excluded from the build context"


# -- docker compose ----------------------------------------------------------------------


def identity_of(args) -> str:
    """The identity a service logs in as: its config is /etc/slearn/auth/<identity>.json5."""
    m = re.fullmatch(r"/etc/slearn/auth/(.+)\.json5", args.zenoh_config)
    assert m, f"{args.zenoh_config}: not an identity's config"
    return m.group(1)


def check_identity(argv: list[str], args) -> None:
    """A service runs as the identity of its role and id, so the ACL lets it do its job."""
    role_id = {"engine": getattr(args, "id", None) or keys.DEFAULT_ENGINE}.get(argv[0], getattr(args, "id", None))
    assert identity_of(args) == make_acl().username(keys.DEFAULT_NAMESPACE, argv[0], role_id), argv


def test_compose_runs_router_engine_planner_and_worlds_with_their_identities():
    (compose,) = load_yaml(DEPLOY / "compose.yaml")
    services = compose["services"]
    assert set(services) == {"router", "engine", "planner", "world-w0", "world-w1"}
    for name, svc in services.items():
        assert (DEPLOY / svc["build"]["context"] / svc["build"]["dockerfile"]).resolve() == DEPLOY / "Dockerfile", name
        argv = container_argv(svc.get("entrypoint"), svc.get("command"), {})
        args = slearn_args(argv)
        assert name.split("-")[0] == argv[0], f"service {name} runs `slearn {argv[0]}`"
        if name != "router":  # clients reach the router by its service name, over TLS
            check_identity(argv, args)
            (ep,) = zenoh_json(image_file(args.zenoh_config), "connect/endpoints")
            assert ep == f"tls/router:{ROUTER_PORT}" and "router" in services, name
    router_args = slearn_args(services["router"]["command"])
    assert router_args.zenoh_config == IMAGE_ZENOH + "acl/router-acl.json5", "the default router authenticates"
    listen = zenoh_json(image_file(router_args.zenoh_config), "listen/endpoints")
    assert services["router"]["ports"] == [f"{endpoint_port(listen[0])}:{endpoint_port(listen[0])}"]
    engine = services["engine"]
    data = slearn_args(engine["command"]).data
    volume, target = engine["volumes"][0].split(":")[:2]
    assert target == data and volume in compose["volumes"], "the library lives on a named volume"
    assert engine["deploy"]["replicas"] == 1, "the engine is the single writer"


# -- Kubernetes --------------------------------------------------------------------------


def k8s_objects() -> dict[tuple[str, str], dict]:
    out = {}
    for path in sorted((DEPLOY / "k8s").glob("*.yaml")):
        for doc in load_yaml(path):
            assert {"apiVersion", "kind"} <= set(doc), path
            if doc["kind"] != "Kustomization":
                out[(doc["kind"], doc["metadata"]["name"])] = doc
    return out


def pod_argv(obj: dict) -> list[tuple[dict, list[str]]]:
    spec = obj["spec"]["template"]["spec"]
    return [(c, container_argv(c.get("command"), c.get("args"), {})) for c in spec["containers"]]


def test_kubernetes_manifests_match_the_cli_and_the_router_port():
    (kust,) = load_yaml(DEPLOY / "k8s" / "kustomization.yaml")
    for r in kust["resources"]:
        assert (DEPLOY / "k8s" / r).is_file(), r
    objs = k8s_objects()
    workloads = {name for kind, name in objs if kind in ("Deployment", "StatefulSet")}
    assert workloads == {"router", "engine", "planner", "world-w0", "world-w1"}
    for (kind, name), obj in objs.items():
        if kind in ("Deployment", "StatefulSet"):
            assert obj["spec"]["selector"]["matchLabels"].items() <= obj["spec"]["template"]["metadata"]["labels"].items()
            for container, argv in pod_argv(obj):
                args = slearn_args(argv)
                assert container["image"] == "slearn" and argv[0] == name.split("-")[0], name
                if argv[0] != "router":
                    check_identity(argv, args)
                    (ep,) = zenoh_json(image_file(args.zenoh_config), "connect/endpoints")
                    host, port = ep.split("/")[1].rsplit(":", 1)
                    service = objs[("Service", host)]
                    assert int(port) in [p["port"] for p in service["spec"]["ports"]], name
    # Worlds of one id never overlap: one pod each, replaced by Recreate.
    for name in ("world-w0", "world-w1"):
        assert objs[("Deployment", name)]["spec"]["replicas"] == 1
        assert objs[("Deployment", name)]["spec"]["strategy"]["type"] == "Recreate"
    router_dep, router_svc = objs[("Deployment", "router")], objs[("Service", "router")]
    ((container, argv),) = pod_argv(router_dep)
    assert slearn_args(argv).zenoh_config == IMAGE_ZENOH + "acl/router-acl.json5", "the default router authenticates"
    (listen,) = zenoh_json(image_file(slearn_args(argv).zenoh_config), "listen/endpoints")
    assert [p["containerPort"] for p in container["ports"]] == [endpoint_port(listen)]
    assert [(p["port"], p["targetPort"]) for p in router_svc["spec"]["ports"]] == [(endpoint_port(listen),) * 2]
    assert router_svc["spec"]["selector"].items() <= router_dep["spec"]["template"]["metadata"]["labels"].items()
    engine = objs[("Deployment", "engine")]
    assert engine["spec"]["replicas"] == 1 and engine["spec"]["strategy"]["type"] == "Recreate"
    ((container, argv),) = pod_argv(engine)
    (mount,) = [m for m in container["volumeMounts"] if m["mountPath"] == slearn_args(argv).data]
    (vol,) = [v for v in engine["spec"]["template"]["spec"]["volumes"] if v["name"] == mount["name"]]
    assert ("PersistentVolumeClaim", vol["persistentVolumeClaim"]["claimName"]) in objs


def test_every_router_enforces_the_message_size_limits_of_shared_schemas():
    """The routers drop what the services would refuse anyway: the same numbers, one source."""
    from slearn.shared.schemas import Limit

    any_key = lambda topic: f"{keys.ROOT}/*/{topic.format(id='*')}"  # noqa: E731  (any namespace)
    expected = {
        "state": ({"put"}, {any_key(keys.WORLD_STATE)}, Limit.STATE),
        "command": ({"put"}, {any_key(keys.WORLD_COMMAND)}, Limit.COMMAND),
        "reset": ({"put"}, {any_key(keys.WORLD_RESET)}, Limit.RESET),
        "goals": ({"put"}, {any_key(keys.PLANNER_GOALS)}, Limit.GOALS),
        "episode": ({"query"}, {any_key(keys.ENGINE_INGEST)}, Limit.EPISODE),
        "match": ({"query"}, {any_key(keys.ENGINE_MATCH)}, Limit.MATCH),
        "query": ({"query"}, {any_key(t) for t in (keys.ENGINE_STATS, keys.ENGINE_SNAPSHOT, keys.ENGINE_SINCE,
                                                   keys.PLANNER_STATS, keys.WORLD_INFO)}, Limit.REQUEST),
        "changes": ({"put"}, {any_key(keys.ENGINE_CHANGES)}, Limit.CHANGES),
        "curriculum": ({"put"}, {any_key(keys.ENGINE_CURRICULUM)}, Limit.CURRICULUM),
    }
    routers = [f for f in ZENOH.rglob("*.json5") if zenoh_json(f, "mode") == "router"]
    assert len(routers) == 3
    for f in routers:
        got = {r["id"]: (set(r["messages"]), set(r["key_exprs"]), r["size_limit"]) for r in zenoh_json(f, "low_pass_filter")}
        assert got == expected, f
        assert all(r["flows"] == ["ingress"] for r in zenoh_json(f, "low_pass_filter")), f
        assert max(v for n, v in vars(Limit).items() if n.isupper()) < zenoh_json(f, "transport/link/rx/max_message_size"), f
