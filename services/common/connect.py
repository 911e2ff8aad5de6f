"""Opening a Zenoh session for the command line, and saying why when the router refuses it.

``zenoh.open`` reports a refused connection as "Unable to connect" or "Timeout!"; the
reason (an untrusted certificate, a refused password) is only in zenoh's own log. So when
opening fails, each endpoint is probed with Python's own sockets and TLS, with the
config's certificates, and the first reason found is reported: nothing listens there, the
router speaks TLS, the router's certificate is not trusted or not for that name, the
router refused our certificate, or, when the link itself is fine, the router refused the
session (its user and password).
"""

from __future__ import annotations

import json
import socket
import ssl


def open_session(conf):
    """``zenoh.open(conf)``, or SystemExit with what went wrong when no router takes us."""
    import zenoh

    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        if "connect" not in str(e):
            raise
        reasons = [f"  {r}" for r in diagnose(conf)]
        raise SystemExit("\n".join([f"cannot connect to a router: {str(e).split(' at /')[0]}", *reasons])) from None


def _get(conf, key: str):
    try:
        return json.loads(conf.get_json(key))
    except Exception:  # absent from this config
        return None


def diagnose(conf) -> list[str]:
    """One line per connect endpoint: the reason it refused this config, as far as it can tell."""
    endpoints = _get(conf, "connect/endpoints") or []
    if isinstance(endpoints, dict):  # per-mode lists
        endpoints = endpoints.get(_get(conf, "mode") or "client", [])
    return [f"{ep}: {why(ep, conf)}" for ep in endpoints]


def split_endpoint(endpoint: str) -> tuple[str, str, str]:
    """``tls/[::1]:7447?x#y`` -> ("tls", "::1", "7447"); a path endpoint's host is its path."""
    proto, _, address = endpoint.split("#")[0].split("?")[0].partition("/")
    host, _, port = address.rpartition(":") if ":" in address else (address, "", "")
    return proto, host.strip("[]"), port


def why(endpoint: str, conf, timeout: float = 3.0) -> str:
    proto, host, port = split_endpoint(endpoint)
    allowed = _get(conf, "transport/link/protocols")
    if allowed and proto not in allowed:
        return f"this config allows only {', '.join(allowed)} links (transport/link/protocols), not {proto}"
    if proto not in ("tcp", "tls"):
        return f"cannot check a {proto} endpoint"
    try:
        raw = socket.create_connection((host, int(port)), timeout=timeout)
    except (OSError, ValueError) as e:
        return f"nothing accepts connections there ({e}): is the router up, and is this its address?"
    with raw:
        tls = _get(conf, "transport/link/tls") or {}
        if proto == "tcp":
            if _speaks_tls((host, int(port)), timeout):
                return "the router speaks TLS: connect with tls/... and a TLS config (docs/security.md)"
        else:
            problem = _tls_problem(raw, host, tls, timeout)
            if problem:
                return problem
    user = _get(conf, "transport/auth/usrpwd/user")
    if user:
        return (f"the link is fine, but the router refused the session: most likely it does not accept user "
                f"{user!r} with this password")
    return ("the link is fine, but the router refused the session: it probably wants a user and password "
            "(an identity's config from make_acl.py secrets) or a client certificate")


def _speaks_tls(address: tuple[str, int], timeout: float) -> bool:
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE
    try:
        with ctx.wrap_socket(socket.create_connection(address, timeout=timeout)):
            return True
    except (OSError, ssl.SSLError):
        return False


def _tls_problem(raw: socket.socket, host: str, tls: dict, timeout: float) -> str | None:
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.check_hostname = bool(tls.get("verify_name_on_connect", True))
    try:
        ca = tls.get("root_ca_certificate")
        if ca:
            ctx.load_verify_locations(ca)
        else:
            ctx.load_default_certs()
        if tls.get("enable_mtls"):
            ctx.load_cert_chain(tls["connect_certificate"], tls["connect_private_key"])
    except (OSError, KeyError, ssl.SSLError) as e:
        return f"this config's certificates cannot be loaded: {e}"
    try:
        with ctx.wrap_socket(raw, server_hostname=host, do_handshake_on_connect=True) as s:
            # TLS 1.3: the router judges our certificate after the handshake; a refusal
            # arrives as an alert on the first read, silence means it took it.
            s.settimeout(0.5)
            try:
                s.recv(1)
            except (TimeoutError, socket.timeout):
                return None
            except ssl.SSLError as e:
                return f"the router refused this client's certificate ({e.reason}): mTLS needs a client certificate of its CA"
    except ssl.SSLCertVerificationError as e:
        return (f"the router's certificate is not trusted ({e.verify_message}): check root_ca_certificate "
                f"and that the certificate was made for {host!r}")
    except (OSError, ssl.SSLError) as e:
        return f"the TLS handshake failed: {e}"
    return None
