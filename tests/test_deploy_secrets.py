"""Who can read which secret: `make_acl.py secrets` makes one file (compose) and one Secret
(Kubernetes) per identity, and every service and pod of deploy/ mounts its own identity's
and nobody else's. Checked by parsing, like tests/test_deploy_files.py: no docker engine
or cluster runs here.
"""

from __future__ import annotations

import json
import re
import stat

import pytest
import zenoh

from _zenoh_harness import DEPLOY, ZENOH
from test_deploy_files import (IMAGE_ZENOH, container_argv, identity_of, k8s_objects, load_yaml, make_acl, slearn_args,
                               zenoh_json)

ROUTER = "router"  # what the router is known by below: it mounts the router's secrets


@pytest.fixture(scope="module")
def acl():
    return make_acl()


@pytest.fixture(scope="module")
def secrets_dir(tmp_path_factory, acl):
    out = tmp_path_factory.mktemp("deploy") / "secrets"
    assert acl.main(["secrets", str(out)]) == 0
    return out


def mode(path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_make_acl_secrets_writes_one_password_file_and_one_secret_per_identity(secrets_dir, acl):
    users = acl.identities()
    assert {"engine-main", "planner-p0", "world-w0", "client", "operator"} <= set(users)
    lines = dict(line.split(":", 1) for line in (secrets_dir / "auth" / "users.txt").read_text().splitlines())
    assert list(lines) == users and len(set(lines.values())) == len(users), "one distinct password per identity"
    for user in users:
        conf = zenoh.Config.from_file(str(secrets_dir / "auth" / f"{user}.json5"))
        assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == user
        assert json.loads(conf.get_json("transport/auth/usrpwd/password")) == lines[user]
        assert (secrets_dir / "tls" / f"{user}.pem").is_file(), f"no mTLS certificate for {user}"
    for name in ("ca.pem", "ca-key.pem", "router.pem", "router-key.pem", "router-link.pem", "router-link-key.pem"):
        assert (secrets_dir / "tls" / name).is_file(), name
    assert {mode(d) for d in (secrets_dir, secrets_dir / "auth", secrets_dir / "tls")} == {0o700}
    assert mode(secrets_dir / "tls" / "ca-key.pem") == mode(secrets_dir / "kubernetes.yaml") == 0o600
    # Kubernetes: the public CA, the router's Secret, and per identity a Secret of one file.
    docs = {(d["kind"], d["metadata"]["name"]): d for d in load_yaml(secrets_dir / "kubernetes.yaml")}
    expected = {("ConfigMap", "slearn-ca"): {"ca.pem": secrets_dir / "tls" / "ca.pem"},
                ("Secret", "slearn-router"): {"users.txt": secrets_dir / "auth" / "users.txt",
                                              "router.pem": secrets_dir / "tls" / "router.pem",
                                              "router-key.pem": secrets_dir / "tls" / "router-key.pem"}}
    expected |= {("Secret", acl.provision.secret_name(u)): {f"{u}.json5": secrets_dir / "auth" / f"{u}.json5"} for u in users}
    assert set(docs) == set(expected)
    for ref, files in expected.items():
        data = docs[ref].get("data") or docs[ref]["stringData"]
        assert data == {key: path.read_text() for key, path in files.items()}, ref


# -- docker compose ------------------------------------------------------------------------


def compose_identity(svc) -> tuple[str, object]:
    args = slearn_args(container_argv(svc.get("entrypoint"), svc.get("command"), {}))
    return (ROUTER if args.command == "router" else identity_of(args)), args


def test_no_compose_service_can_read_another_identitys_file(secrets_dir):
    (compose,) = load_yaml(DEPLOY / "compose.yaml")
    files = {name: s["file"] for name, s in compose["secrets"].items()}
    assert len(set(files.values())) == len(files), "two secrets name one file"
    router_conf = ZENOH / "acl" / "router-acl.json5"
    for name, svc in compose["services"].items():
        who, args = compose_identity(svc)
        mounts = {s["source"]: s["target"] for s in svc["secrets"]}
        tls = zenoh_json(router_conf if who == ROUTER else (ZENOH / "acl" / "client-acl.json5"), "transport/link/tls")
        if who == ROUTER:
            wanted = {"ca": tls["root_ca_certificate"], "router-cert": tls["listen_certificate"],
                      "router-key": tls["listen_private_key"],
                      "users": zenoh_json(router_conf, "transport/auth/usrpwd/dictionary_file")}
        else:
            wanted = {"ca": tls["root_ca_certificate"], who: args.zenoh_config}
            assert files[who] == f"./secrets/auth/{who}.json5", f"{name}: secret {who} is another identity's file"
        assert mounts == wanted, f"{name} mounts {sorted(mounts)}, it should mount exactly {sorted(wanted)}"
        for source in mounts:  # each is a file that `make_acl.py secrets deploy/secrets` writes
            assert files[source].startswith("./secrets/") and (secrets_dir / files[source][len("./secrets/"):]).is_file()
    assert files["ca"] == "./secrets/tls/ca.pem" and files["users"] == "./secrets/auth/users.txt"
    assert (files["router-cert"], files["router-key"]) == ("./secrets/tls/router.pem", "./secrets/tls/router-key.pem")


# -- Kubernetes ------------------------------------------------------------------------------


def readable(spec: dict, container: dict, generated: dict) -> dict[str, tuple[str, str, str]]:
    """path in the container -> (kind, name, key) of every ConfigMap or Secret entry it can
    read, a whole object being every key that make_acl.py puts in it (``generated``)."""
    volumes = {v["name"]: v for v in spec.get("volumes", [])}
    out: dict[str, tuple[str, str, str]] = {}
    for env in container.get("env", []):
        ref = (env.get("valueFrom") or {}).get("secretKeyRef")
        if ref:
            out[f"$env:{env['name']}"] = ("Secret", ref["name"], ref["key"])
    for env in container.get("envFrom", []):
        if "secretRef" in env:
            out[f"$envFrom:{env['secretRef']['name']}"] = ("Secret", env["secretRef"]["name"], "*")
    for mount in container.get("volumeMounts", []):
        vol = volumes[mount["name"]]
        sources = vol["projected"]["sources"] if "projected" in vol else [vol]
        for src in sources:
            if "secret" in src:
                kind, ref = "Secret", src["secret"]
                name = ref.get("secretName") or ref["name"]
            elif "configMap" in src:
                kind, ref = "ConfigMap", src["configMap"]
                name = ref["name"]
            else:
                continue
            assert (kind, name) in generated, f"{kind} {name} is not one that make_acl.py secrets makes"
            obj = generated[(kind, name)]
            items = ref.get("items") or [{"key": key, "path": key} for key in (obj.get("data") or obj["stringData"])]
            for item in items:
                out[f"{mount['mountPath']}/{item['path']}"] = (kind, name, item["key"])
    return out


def test_no_kubernetes_pod_can_read_another_identitys_secret(secrets_dir, acl):
    generated = {(d["kind"], d["metadata"]["name"]): d for d in load_yaml(secrets_dir / "kubernetes.yaml")}
    workloads = [(name, obj) for (kind, name), obj in k8s_objects().items() if kind in ("Deployment", "StatefulSet")]
    assert {name for name, _ in workloads} == {"router", "engine", "planner", "world-w0", "world-w1"}
    for name, obj in workloads:
        spec = obj["spec"]["template"]["spec"]
        assert spec.get("automountServiceAccountToken") is False, f"{name} gets a service account token"
        (container,) = spec["containers"]
        args = slearn_args(container_argv(container.get("command"), container.get("args"), {}))
        who = ROUTER if args.command == "router" else identity_of(args)
        files = readable(spec, container, generated)
        own = "slearn-router" if who == ROUTER else acl.provision.secret_name(who)
        for path, (kind, ref, key) in files.items():
            assert (kind, ref) in {("Secret", own), ("ConfigMap", "slearn-ca")}, f"{name} ({who}) can read {kind} {ref}"
            assert key in (generated[(kind, ref)].get("data") or generated[(kind, ref)]["stringData"]), (name, ref, key)
        # ...and it can read what its config needs, where the config looks for it.
        if who == ROUTER:
            conf = ZENOH / "acl" / "router-acl.json5"
            assert args.zenoh_config == IMAGE_ZENOH + "acl/router-acl.json5"
            tls = zenoh_json(conf, "transport/link/tls")
            needed = {tls["root_ca_certificate"]: "ca.pem", tls["listen_certificate"]: "router.pem",
                      tls["listen_private_key"]: "router-key.pem",
                      zenoh_json(conf, "transport/auth/usrpwd/dictionary_file"): "users.txt"}
        else:
            ca = zenoh_json(ZENOH / "acl" / "client-acl.json5", "transport/link/tls")["root_ca_certificate"]
            needed = {ca: "ca.pem", args.zenoh_config: f"{who}.json5"}
        assert {path: files[path][2] for path in needed if path in files} == needed, f"{name} misses a file it needs"
    # A world pod of one identity cannot be the other's: ids, configs and Secrets agree.
    worlds = {name: identity_of(slearn_args(container_argv(None, obj["spec"]["template"]["spec"]["containers"][0]["args"], {})))
              for name, obj in workloads if name.startswith("world-")}
    assert worlds == {"world-w0": "world-w0", "world-w1": "world-w1"}
    assert all(re.fullmatch(r"slearn-[a-z0-9.-]+", acl.provision.secret_name(u)) for u in acl.identities())
