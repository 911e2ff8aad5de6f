"""The secrets of one slearn deployment, made by ``make_acl.py secrets OUT``; never committed.

    OUT/tls/   ca.pem, ca-key.pem (move it offline), router.pem and router-key.pem (the
               router's server certificate), router-link.pem (router networks) and one
               client certificate per identity (mTLS), from make-certs.sh
    OUT/auth/  users.txt (the router's user:password dictionary) and <identity>.json5 (the
               client config of one identity: client-acl.json5 with its user and password)
    OUT/kubernetes.yaml  the ConfigMap slearn-ca (ca.pem, public), the Secret slearn-router
               (users.txt and the router's key) and one Secret slearn-<identity> per identity
               holding that identity's client config only

Every deployment mounts each process's own file and nothing else: deploy/compose.yaml
mounts single files of deploy/secrets, the Kubernetes pods one Secret each.
"""

from __future__ import annotations

import json
import os
import re
import secrets as _secrets
import subprocess
from pathlib import Path

HERE = Path(__file__).resolve().parent
CLIENT_TEMPLATE = HERE / "client-acl.json5"
MAKE_CERTS = HERE.parent / "tls" / "make-certs.sh"
ROUTER_NAMES = ("router", "localhost", "127.0.0.1", "::1")
# docker compose bind-mounts a secret file with its host mode and owner (it cannot change
# them), so the image's user must be able to read it: the folders are the owner's alone
# (0700) and the files in them world-readable, except the CA's key, which nothing mounts.
DIR_MODE, FILE_MODE, CA_KEY_MODE = 0o700, 0o644, 0o600


def client_config(user: str, password: str, template: str | None = None) -> str:
    text = CLIENT_TEMPLATE.read_text() if template is None else template
    text, n_user = re.subn(r'(\buser:\s*)"[^"]*"', lambda m: m.group(1) + json.dumps(user), text)
    text, n_pw = re.subn(r'(\bpassword:\s*)"[^"]*"', lambda m: m.group(1) + json.dumps(password), text)
    if n_user != 1 or n_pw != 1:
        raise ValueError("the client template must hold exactly one user and one password")
    return text


def _folder(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    path.chmod(DIR_MODE)
    return path


def write_secrets(out: str | Path, users: list[str]) -> dict[str, str]:
    """users.txt plus one client config per user in ``out``; returns the new passwords."""
    out = _folder(Path(out))
    passwords = {u: _secrets.token_urlsafe(24) for u in users}
    files = {"users.txt": "".join(f"{u}:{p}\n" for u, p in passwords.items()),
             **{f"{u}.json5": client_config(u, p) for u, p in passwords.items()}}
    for name, text in files.items():
        (out / name).write_text(text)
        (out / name).chmod(FILE_MODE)
    return passwords


def write_certificates(out: str | Path, names: list[str], router_names=ROUTER_NAMES, days: int | None = None) -> Path:
    """The CA (kept if ``out`` has one), the router's certificates and one per name."""
    out = _folder(Path(out))
    env = {**os.environ, "SLEARN_CERT_NAMES": " ".join(names)}
    if days is not None:
        env["SLEARN_CERT_DAYS"] = str(days)
    subprocess.run(["sh", str(MAKE_CERTS), str(out), *router_names], check=True, env=env, capture_output=True)
    for pem in out.glob("*.pem"):
        pem.chmod(CA_KEY_MODE if pem.name == "ca-key.pem" else FILE_MODE)
    return out


def secret_name(identity: str) -> str:
    """The Kubernetes Secret of an identity: a DNS subdomain name."""
    name = "slearn-" + identity.lower().replace("_", "-")
    if not re.fullmatch(r"[a-z0-9]([-a-z0-9.]{0,251}[a-z0-9])?", name):
        raise ValueError(f"{identity}: no valid Kubernetes Secret name for it ({name})")
    return name


def kubernetes_secrets(tls: Path, auth: Path, users: list[str]) -> str:
    """One YAML stream: the CA as a ConfigMap, the router's Secret, one Secret per identity."""
    names = [secret_name(u) for u in users]
    if len(set(names)) != len(names) or "slearn-router" in names:
        raise ValueError("two identities map to one Kubernetes Secret name")

    def doc(kind: str, name: str, files: dict[str, Path], component: str) -> str:
        field = "data" if kind == "ConfigMap" else "stringData"
        body = "".join(f"  {key}: {json.dumps(path.read_text())}\n" for key, path in files.items())
        return (f"apiVersion: v1\nkind: {kind}\nmetadata:\n  name: {name}\n"
                f"  labels: {{app.kubernetes.io/name: slearn, app.kubernetes.io/component: {component}}}\n"
                + ("type: Opaque\n" if kind == "Secret" else "") + f"{field}:\n{body}")

    docs = [doc("ConfigMap", "slearn-ca", {"ca.pem": tls / "ca.pem"}, "tls"),
            doc("Secret", "slearn-router", {"users.txt": auth / "users.txt", "router.pem": tls / "router.pem",
                                            "router-key.pem": tls / "router-key.pem"}, "router")]
    docs += [doc("Secret", secret_name(u), {f"{u}.json5": auth / f"{u}.json5"}, u) for u in users]
    return ("# GENERATED by `make_acl.py secrets`: the secrets of one deployment. Keep this file\n"
            "# secret; apply it with `kubectl -n slearn apply -f kubernetes.yaml`.\n"
            + "---\n".join(docs))


def provision(out: str | Path, users: list[str], router_names=ROUTER_NAMES) -> dict[str, str]:
    """Everything of OUT (see the module's docstring); returns the passwords."""
    out = _folder(Path(out))
    tls = write_certificates(out / "tls", users, router_names)
    passwords = write_secrets(out / "auth", users)
    k8s = out / "kubernetes.yaml"
    k8s.write_text(kubernetes_secrets(tls, out / "auth", users))
    k8s.chmod(CA_KEY_MODE)
    return passwords
