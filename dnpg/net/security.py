"""Per-run credentials and the router's access control (Zenoh usrpwd auth + ``access_control``).

``dnpg run`` calls :func:`provision` once: every process gets its own user name and random password
in RUN_DIR/secrets/<user>.secret (directory 0700, files 0600, created with that mode before a byte
is written, then renamed into place), and the router gets the ``user:password`` dictionary
(``transport/auth/usrpwd/dictionary_file``) and an ACL file. The ACL is default-deny, per user name:

* ``ingress`` = what a client sends to the router (its puts, its subscriber / token declarations);
* ``egress``  = what the router forwards to a client (puts on keys it subscribed, token
  declarations it watches).

Who may publish and read what comes from the route table (``dnpg.wire.routes``): agent i publishes
agent/<i>/{theta,W/<p>,report} and its token alive/agent/<i>; it reads the clock (clock/{round,live,resend,stop}),
env/batch, its own env/reward/<i> only, and agent/<j>/W/<p> of each neighbour j in phase p of the schedule.
The envserver publishes env/{batch,eval,reward/*} and reads the clock and agent/*/theta. The coordinator
publishes clock/* and control/ack, reads agent/*/report, env/eval and control/request (never W or a reward)
and watches every token. The recorder reads everything and publishes nothing. cli (``dnpg isolate / heal /
stop``): publishes control/request, receives control/ack. A denied subscription is
refused at the router (a wildcard that is wider than the allowed keys is not "included" in them:
Zenoh's ACL matches a rule only when its key expression includes the message's), and a put is
delivered to a client only on a key that client may receive, so ``env/reward/1`` never reaches
agent 2 whatever it subscribes to.

With ``tls_names`` (``dnpg run --tls``, ``dnpg prepare --tls``) ``provision`` also makes a per-run CA and one
certificate per user (dnpg.net.tls): each goes into that user's own secret file, the router's into
router.tls.json, and the ACL's subjects are bound to their certificates' common names (the ACL itself is
built here as without TLS). ``router_auth`` refuses a router without dictionary and ACL unless ``no_auth``.

The optional test channel (``provision(..., test_channel=True)``; ``dnpg run`` does it only when
DNPG_TEST_CHANNEL=1 is set) adds a user ``tester`` that may publish on every key of the run: the
fuzz tests use it to reach the cores' validation through a live run.
"""
from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from dnpg.errors import UserError  # light imports only: the router process loads this module (no torch)
from dnpg.store.atomic import atomic_write

SECRETS_DIR = "secrets"
DICTIONARY = "router.dictionary"
ACL_FILE = "router.acl.json"
TEST_USER = "tester"
TEST_CHANNEL_ENV = "DNPG_TEST_CHANNEL"


@dataclass(frozen=True)
class Credentials:
    user: str
    password: str
    tls: dict | None = None  # {"ca", "cert", "key"} PEMs of a --tls run (dnpg.net.tls), checked on reading

    def client_json5(self) -> dict:
        """Zenoh client config entries that authenticate as this user (and, with TLS, its certificate)."""
        from dnpg.net.tls import client_json5
        return {"transport/auth/usrpwd/user": self.user, "transport/auth/usrpwd/password": self.password,
                **(client_json5(self.tls) if self.tls else {})}


@dataclass(frozen=True)
class RunSecrets:
    dir: Path
    files: dict[str, Path]  # user -> its secret file
    dictionary: Path
    acl: Path
    tls: Path | None = None  # the router's certificate, key and the run's CA (--tls only)

    def secret(self, user: str) -> Path:
        return self.files[user]


def user_name(role: str, ident: int | str = 0) -> str:
    """The user name of a process: ``agent-<i>``, ``envserver``, ``coordinator``, ``recorder``."""
    return f"agent-{ident}" if role == "agent" else role


# ---- files ------------------------------------------------------------------------------------
def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically; the file has mode 0600 from its creation on (mkstemp's)."""
    atomic_write(path, text, mode=0o600)


def _private_dir(path: Path) -> Path:
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(path, 0o700)
    return path


def read_secret(path: str | Path) -> Credentials:
    """The credentials in a secret file; a missing, unreadable or malformed file is a UserError."""
    try:
        data = json.loads(Path(path).read_text())
        user, password = data["user"], data["password"]
        if not (isinstance(user, str) and isinstance(password, str) and user and password):
            raise ValueError
    except OSError as e:
        raise UserError(f"--secret {path}: cannot read the secret file ({e.strerror or e})") from None
    except (ValueError, KeyError, TypeError):
        raise UserError(f"--secret {path}: not a dnpg secret file (JSON with user and password)") from None
    tls = data.get("tls")
    if tls is not None:  # a --tls run: the certificate must be this user's, from the CA in the same file
        from dnpg.net.tls import check_bundle
        check_bundle(tls, user, f"--secret {path}")
    return Credentials(user, password, tls)


def client_auth(secret: str | Path | None) -> dict:
    """Zenoh config entries for ``--secret FILE`` (none without a secret: an open router)."""
    return {} if secret is None else read_secret(secret).client_json5()


# ---- the access-control list ------------------------------------------------------------------
def permissions(problem, run: str, test_channel: bool = False) -> dict[str, dict[str, list[str]]]:
    """user -> {"publish", "subscribe", "token", "watch"}: the key expressions each may use, from the route table
    (dnpg.wire.routes: the same table every role's subscriptions come from)."""
    from dnpg.model.problem import agent_phase_neighbours
    from dnpg.wire import routes as rt
    k = rt.Keys(run)
    perms: dict[str, dict[str, list[str]]] = {}

    def entry(role: str, ident: int = 0, neighbours=()) -> dict[str, list[str]]:
        return {"publish": rt.publications(k, role, ident), "subscribe": rt.subscriptions(k, role, ident, neighbours),
                "token": [k.alive(role, ident)] if role != "cli" else [],
                "watch": [f"{k.alive_prefix}**"] if role in rt.TOKEN_WATCHERS else []}

    for i in range(1, problem.n + 1):
        perms[user_name("agent", i)] = entry("agent", i, agent_phase_neighbours(problem, i))
    for role, user in (("env", "envserver"), ("coord", "coordinator"), ("recorder", "recorder"), ("cli", "cli")):
        perms[user] = entry(role)
    if test_channel:
        perms[TEST_USER] = {"publish": [k.all], "subscribe": [], "token": [], "watch": []}
    return perms


def root_all(key: str) -> str:
    """``dnpg/v1/<run>/**`` for any key of that run."""
    return "/".join(key.split("/")[:3]) + "/**"


def access_control(perms: dict[str, dict[str, list[str]]]) -> dict:
    """The router's ``access_control`` section (Zenoh 1.10 schema) for these permissions."""
    rules, subjects, policies = [], [], []

    def rule(user: str, what: str, messages: list[str], flow: str, keys: list[str]) -> None:
        if keys:
            rid = f"{user}:{what}"
            rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": messages,
                          "key_exprs": sorted(set(keys))})
            policies[-1]["rules"].append(rid)

    for user, p in perms.items():
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": user, "subjects": [user], "rules": []})
        rule(user, "publish", ["put"], "ingress", p["publish"])
        # A publisher sends only while it knows a matching subscriber: the router must forward it the
        # subscriber declarations (key expressions only, e.g. the envserver's agent/*/theta, the recorder's
        # **). Only declarations that passed some user's ingress rule exist, so ``root/**`` reveals no more.
        if p["publish"]:
            rule(user, "publish-matching", ["declare_subscriber"], "egress", [root_all(p["publish"][0])])
        rule(user, "subscribe", ["declare_subscriber"], "ingress", p["subscribe"])
        rule(user, "receive", ["put"], "egress", p["subscribe"])
        rule(user, "token", ["liveliness_token"], "ingress", p["token"])
        rule(user, "watch", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", p["watch"])
        rule(user, "watch-receive", ["liveliness_token"], "egress", p["watch"])
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ---- provisioning -----------------------------------------------------------------------------
def provision(run_dir: Path, problem, run: str, test_channel: bool = False,
              tls_names: list[str] | None = None) -> RunSecrets:
    """Fresh credentials for every process of this run, the router's dictionary and its ACL; with
    ``tls_names`` (the names clients reach the router by) also a per-run CA and certificates (dnpg.net.tls):
    each user's certificate goes into its own secret file, the router's into router.tls.json."""
    sdir = _private_dir(Path(run_dir) / SECRETS_DIR)
    for old in sdir.iterdir():  # a previous run's secrets must not stay valid
        if old.is_file():
            old.unlink()
    perms = permissions(problem, run, test_channel)
    creds = {u: Credentials(u, secrets.token_urlsafe(24)) for u in perms}
    control = access_control(perms)
    bundles, tls_file = {}, None
    if tls_names is not None:
        from dnpg.net import tls
        bundles, router_bundle = tls.provision_tls(list(perms), run, tls_names)
        control = tls.bind_common_names(control)  # a certificate acts only together with its own user
        tls_file = sdir / tls.ROUTER_TLS
        _write_private(tls_file, json.dumps(router_bundle, indent=1))
    files = {}
    for u, c in creds.items():
        files[u] = sdir / f"{u}.secret"
        extra = {"tls": bundles[u]} if u in bundles else {}
        _write_private(files[u], json.dumps({"user": c.user, "password": c.password, "run": run, **extra}))
    dictionary = sdir / DICTIONARY
    _write_private(dictionary, "".join(f"{c.user}:{c.password}\n" for c in creds.values()))
    acl = sdir / ACL_FILE
    _write_private(acl, json.dumps(control, indent=1))
    return RunSecrets(sdir, files, dictionary, acl, tls_file)


def router_auth(dictionary: str | Path | None, acl: str | Path | None, no_auth: bool = False) -> dict:
    """Zenoh router config entries for ``--dictionary FILE --acl FILE``. Both are required, or neither
    with an explicit ``no_auth`` (an open router is never a default)."""
    if no_auth and (dictionary is not None or acl is not None):
        raise UserError("--no-auth runs an open router: give it no --dictionary / --acl")
    if not no_auth and (dictionary is None or acl is None):
        missing = " and ".join(f for f, v in (("--dictionary", dictionary), ("--acl", acl)) if v is None)
        raise UserError(f"no {missing}: the router enforces authentication and access control "
                        f"(RUN_DIR/secrets/{DICTIONARY} and {ACL_FILE} from dnpg prepare); --no-auth for an open router")
    extra: dict = {}
    if dictionary is not None:
        if not os.access(dictionary, os.R_OK):
            raise UserError(f"--dictionary {dictionary}: cannot read the file")
        extra["transport/auth/usrpwd/dictionary_file"] = str(Path(dictionary).resolve())
    if acl is not None:
        try:
            extra["access_control"] = json.loads(Path(acl).read_text())
        except OSError as e:
            raise UserError(f"--acl {acl}: cannot read the file ({e.strerror or e})") from None
        except ValueError as e:
            raise UserError(f"--acl {acl}: not JSON ({e})") from None
    return extra
