"""Per-run TLS: a CA made for one run, one certificate per process, the router's certificate.

``dnpg prepare --tls`` and ``dnpg run --tls`` call :func:`provision_tls` from ``security.provision``:

* a fresh CA (ECDSA P-256, CN ``dnpg run <run> CA``) signs every certificate and is then forgotten: its
  private key is never written anywhere, so nobody can issue a further certificate for this run;
* every user (``agent-<i>``, ``envserver``, ``coordinator``, ``recorder``, ``cli``) gets a client
  certificate whose common name **is** its user name. The secret file of that user holds its password,
  the CA certificate, its certificate and its private key (one file per process, mode 0600);
* the router gets a server certificate for the names clients connect to (``--router tls/HOST:PORT``:
  HOST, plus ``localhost``, 127.0.0.1 and ::1), in ``secrets/router.tls.json`` (0600).

Zenoh 1.10 side (``transport/link/tls``): the router listens on ``tls/`` endpoints with
``listen_certificate`` / ``listen_private_key`` and ``enable_mtls`` (a client must present a certificate
signed by ``root_ca_certificate``, the run's CA, or the TLS handshake fails); clients verify the router's
certificate against the same CA and its name (``verify_name_on_connect``). The PEMs travel inside the
config as the ``*_base64`` variants, so no PEM file is ever written.

Binding a certificate to its user: Zenoh's ACL matches a subject when *all* its attributes match the
session (``usernames`` from usrpwd auth AND ``cert_common_names`` from the client certificate), so
:func:`bind_common_names` adds ``cert_common_names: [<user>]`` to every subject of the ACL that
``security.access_control`` built. A session authenticated as ``agent-1`` with agent 2's certificate
(or without a certificate, e.g. over a tcp/ link) matches no subject and gets ``default_permission:
deny`` on every message: it can neither act as agent 1 nor as agent 2. Zenoh does not close such a
session; dnpg's own processes refuse to start with a certificate that is not their user's
(:func:`check_bundle`: one line, exit 2).
"""
from __future__ import annotations

import base64
import datetime as dt
import ipaddress
import json
from pathlib import Path

from dnpg.errors import UserError  # light imports only: the router process loads this module (no torch)

ROUTER_TLS = "router.tls.json"
TLS_KEY = "transport/link/tls"
VALID_DAYS = 30
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")


# ---- certificates ----------------------------------------------------------------------------
def _x509():
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _pem_key(key) -> str:
    _, _, serialization, _, _, _ = _x509()
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption()).decode()


def _pem_cert(cert) -> str:
    _, _, serialization, _, _, _ = _x509()
    return cert.public_bytes(serialization.Encoding.PEM).decode()


def _san(names: list[str]):
    x509 = _x509()[0]
    out = []
    for name in dict.fromkeys(names):  # keep order, drop duplicates
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(name.strip("[]"))))
        except ValueError:
            out.append(x509.DNSName(name))
    return x509.SubjectAlternativeName(out)


class _CA:
    """A CA that lives in memory only (its key is never serialised)."""

    def __init__(self, run: str) -> None:
        x509, hashes, _, ec, _, NameOID = _x509()
        self.key = ec.generate_private_key(ec.SECP256R1())
        self.now = dt.datetime.now(dt.timezone.utc)
        self.name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"dnpg run {run} CA")])
        self.cert = (x509.CertificateBuilder().subject_name(self.name).issuer_name(self.name)
                     .public_key(self.key.public_key()).serial_number(x509.random_serial_number())
                     .not_valid_before(self.now - dt.timedelta(hours=1))
                     .not_valid_after(self.now + dt.timedelta(days=VALID_DAYS))
                     .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                     .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                                  key_encipherment=False, data_encipherment=False,
                                                  key_agreement=False, key_cert_sign=True, crl_sign=True,
                                                  encipher_only=False, decipher_only=False), critical=True)
                     .add_extension(x509.SubjectKeyIdentifier.from_public_key(self.key.public_key()), critical=False)
                     .sign(self.key, hashes.SHA256()))
        self.pem = _pem_cert(self.cert)

    def issue(self, common_name: str, *, server_names: list[str] | None = None) -> dict[str, str]:
        """A leaf certificate: a client's (CN = its user name) or, with ``server_names``, the router's."""
        x509, hashes, _, ec, EKU, NameOID = _x509()
        key = ec.generate_private_key(ec.SECP256R1())
        b = (x509.CertificateBuilder()
             .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
             .issuer_name(self.name).public_key(key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(self.now - dt.timedelta(hours=1))
             .not_valid_after(self.now + dt.timedelta(days=VALID_DAYS))
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                          data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                          crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
             .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(self.key.public_key()), critical=False)
             .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH if server_names else EKU.CLIENT_AUTH]),
                            critical=False))
        if server_names:
            b = b.add_extension(_san(server_names), critical=False)
        cert = b.sign(self.key, hashes.SHA256())
        return {"ca": self.pem, "cert": _pem_cert(cert), "key": _pem_key(key)}


def router_names(endpoints: list[str], extra: list[str] | None = None) -> list[str]:
    """The names the router's certificate is valid for: the hosts of ``endpoints`` (not wildcards),
    ``extra`` and loopback."""
    from dnpg.net.endpoints import parse_endpoint
    names = []
    for ep in endpoints:
        host = parse_endpoint(ep)[1].strip("[]")
        if host not in ("0.0.0.0", "::"):
            names.append(host)
    return [*names, *(extra or []), *LOOPBACK_NAMES]


def provision_tls(users: list[str], run: str, names: list[str]) -> tuple[dict[str, dict], dict]:
    """({user: {"ca", "cert", "key"}}, the router's bundle) for one run; the CA's key is dropped."""
    ca = _CA(run)
    bundles = {u: ca.issue(u) for u in users}
    router = {"run": run, "names": list(dict.fromkeys(names)), **ca.issue("router", server_names=names)}
    return bundles, router


# ---- checks ----------------------------------------------------------------------------------
def check_bundle(bundle: dict, user: str, where: str) -> None:
    """A client bundle must be this user's: its certificate signed by the bundle's CA, its common name the
    user name, its private key the certificate's, and valid now. Anything else is a one-line UserError."""
    x509, _, serialization, ec, _, NameOID = _x509()
    try:
        ca = x509.load_pem_x509_certificate(bundle["ca"].encode())
        cert = x509.load_pem_x509_certificate(bundle["cert"].encode())
        key = serialization.load_pem_private_key(bundle["key"].encode(), password=None)
    except (KeyError, TypeError, ValueError, AttributeError):
        raise UserError(f"{where}: the TLS part is not a CA certificate, certificate and key in PEM") from None
    cns = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if cns != [user]:
        raise UserError(f"{where}: the certificate is for {', '.join(map(str, cns)) or 'nobody'}, not {user}: "
                        f"every process needs its own secret file")
    from cryptography.exceptions import InvalidSignature
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature) as e:  # another issuer, key type or signature
        raise UserError(f"{where}: the certificate of {user} is not signed by the CA in the file ({type(e).__name__})") from None
    pub = serialization.PublicFormat.SubjectPublicKeyInfo
    enc = serialization.Encoding.DER
    if key.public_key().public_bytes(enc, pub) != cert.public_key().public_bytes(enc, pub):
        raise UserError(f"{where}: the private key is not the key of {user}'s certificate")
    now = dt.datetime.now(dt.timezone.utc)
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        raise UserError(f"{where}: the certificate of {user} is valid only from {cert.not_valid_before_utc:%Y-%m-%d %H:%M} "
                        f"to {cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC")


def _b64(pem: str) -> str:
    return base64.b64encode(pem.encode()).decode()


# ---- Zenoh config entries --------------------------------------------------------------------
def client_json5(bundle: dict) -> dict:
    """Client entries: trust the run's CA (and verify the router's name), present this process's certificate."""
    return {f"{TLS_KEY}/root_ca_certificate_base64": _b64(bundle["ca"]),
            f"{TLS_KEY}/connect_certificate_base64": _b64(bundle["cert"]),
            f"{TLS_KEY}/connect_private_key_base64": _b64(bundle["key"]),
            f"{TLS_KEY}/enable_mtls": True, f"{TLS_KEY}/verify_name_on_connect": True}


def read_router_tls(path: str | Path) -> dict:
    """The router's bundle (``--tls FILE``): a one-line UserError when missing or malformed."""
    try:
        data = json.loads(Path(path).read_text())
        if not all(isinstance(data.get(k), str) and "-----BEGIN" in data[k] for k in ("ca", "cert", "key")):
            raise ValueError
    except OSError as e:
        raise UserError(f"--tls {path}: cannot read the file ({e.strerror or e})") from None
    except (ValueError, AttributeError):
        raise UserError(f"--tls {path}: not a dnpg router TLS file (JSON with ca, cert and key in PEM)") from None
    return data


def router_json5(bundle: dict) -> dict:
    """Router entries: listen with the router's certificate, require a client certificate from the run's CA."""
    return {f"{TLS_KEY}/root_ca_certificate_base64": _b64(bundle["ca"]),
            f"{TLS_KEY}/listen_certificate_base64": _b64(bundle["cert"]),
            f"{TLS_KEY}/listen_private_key_base64": _b64(bundle["key"]),
            f"{TLS_KEY}/enable_mtls": True}


def check_endpoints(endpoints: list[str], tls: bool, flag: str) -> None:
    """With TLS every endpoint is ``tls/`` (a tcp/ link would carry no certificate and, with the bound ACL,
    no right at all); without it none is."""
    for ep in endpoints:
        if tls and not ep.startswith("tls/"):
            raise UserError(f"{flag} {ep}: this run uses TLS; use tls/HOST:PORT")
        if not tls and ep.startswith("tls/"):
            raise UserError(f"{flag} {ep}: a tls/ endpoint needs the run's certificates "
                            f"(a secret file from dnpg prepare --tls / dnpg run --tls)")


def bind_common_names(acl: dict) -> dict:
    """The ACL with every subject's certificate common name bound to its user name (see the module doc)."""
    subjects = [{**s, "cert_common_names": list(s["usernames"])} for s in acl["subjects"]]
    return {**acl, "subjects": subjects}
