"""Who may join the swarm and who may say what: Zenoh's mutual TLS and access control.

A swarm's credentials are a certificate authority of its own and one key + certificate per
member, the hub's with common name ``hub``, agent j's with ``agent-j`` (tools/swarm/credentials.py
makes them), or ``agent-j.gG`` once `skycell credentials revoke` has issued the G-th
generation of j's identity: every member's certificate then records the generations in force
(`generations`), the hub's access control names only those (Zenoh 1.10.2 checks no revocation
list), and so does each agent's for its peers, which also accept the next `GENERATIONS_AHEAD`
generations: a peer started before a revocation cannot know the old name is revoked (Zenoh
builds access control once, when a session opens), but it does not refuse the new one. Each
certificate is checked for its validity dates when it is loaded. Every Zenoh session of
the swarm listens and connects on ``tls/`` endpoints only, with mutual authentication
(`enable_mtls`): a process without a certificate signed by the swarm's CA cannot open a link
at all, so it can neither publish nor subscribe.

Authenticated is not yet authorised: each session also runs Zenoh's access control with
``default_permission: deny`` and rules that bind every key expression to the certificate's
common name of the link a message arrives on (``cert_common_names``, which Zenoh takes from
the verified certificate; Zenoh ids are claims and are not used). Ingress is checked where a
message enters a session, so in peer mode every agent checks what other agents send it
directly, and in router mode the hub's router checks what each client sends before it forwards
anything:

    from hub:      observation {p}/o/{j} and Welcome {p}/w/{j} (to j only), End {p}/e,
                   the hub's liveliness token {p}/h
    from agent-j:  join/leave {p}/j/{j}, action {p}/a/{j}, reports {p}/x/{j},
                   telemetry {p}/t/*/{j} (receiver, then sender), liveliness token {p}/l/{j}

Telemetry's key names its sender for that reason (`Keys.telemetry_from`): the receiver's ACL
lets agent-m put only on ``{p}/t/{me}/{m}``, and the receiver checks that the payload's sender
is the key's. The id in a certificate is the agent's id: a secure hub gives agent-j's
certificate id j and no other, so ids are known when the credentials are made and no message
needs a tag of its own.

What this costs on the telemetry's wire (counted apart from the payload and the Zenoh framing
the overhead figures already hold, `security_bytes`): one TLS 1.3 record per express put, 22
bytes (5 header, 1 inner content type, 16 AEAD tag), the key's sender suffix ``/{j}``, and one
byte of Zenoh framing that a put on the longer key costs. All three measured against the
kernel's TCP counters (tests/test_zenoh_swarm.py, `test_wire_bytes_match_kernel_tcp_counters`:
25 bytes per put for one-digit senders, exactly; over plain TCP the four-chunk key alone costs
payload + key + 8 where the three-chunk one costs + 7).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from skycell.protocol.config import ConfigError
from skycell.protocol.keys import Keys

HUB_NAME = "hub"
TLS_RECORD_BYTES = 22  # TLS 1.3 record header 5 + inner content type 1 + AEAD tag 16
KEY_FRAMING_BYTES = 1  # Zenoh's framing of a put on {p}/t/k/j is one byte more than on {p}/t/k
SWARM_SIZE_RE = re.compile(r"agents=(\d+)")
# a member's common name: agent-J, or agent-J.gG for the G-th generation of its identity
# (G >= 2: `skycell credentials revoke` issued it, and the hub's access control names only it)
_AGENT_RE = re.compile(r"agent-(0|[1-9][0-9]*)(?:\.g([2-9]|[1-9][0-9]+))?")
# a certificate's record of the generations in force (agent id:generation, those >= 2),
# written by `skycell credentials revoke` into an organizational unit of every member's subject
GENERATIONS_RE = re.compile(r"^generations=((?:\d+:\d+)(?:;\d+:\d+)*)?$")

# in peer mode an agent names each peer m by m's generation in force (its own certificate's
# record) and the next few: a member re-issued after this agent's certificate was made is
# still accepted by it (the hub, restarted with its new certificate, refuses the old one).
# More revocations of one member than this before a peer gets its new certificate, and the
# peer refuses the member again (docs/ZENOH.md, "Revocation").
GENERATIONS_AHEAD = 4

READS = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "reply"]
ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
]


class CredentialError(ConfigError):
    """A credential file missing, unreadable or not what its flag needs (the flag, the path,
    what is wrong): the command line prints it as one line, exit status 2."""


def agent_name(j: int, generation: int = 1) -> str:
    """Agent j's common name in its `generation` (1: ``agent-j``; G >= 2: ``agent-j.gG``)."""
    return f"agent-{j}" if generation == 1 else f"agent-{j}.g{generation}"


def agent_id_of(name: str) -> int | None:
    """j for a common name ``agent-j`` or ``agent-j.gG``, else None."""
    m = _AGENT_RE.fullmatch(name)
    return int(m.group(1)) if m else None


def generation_of(name: str) -> int:
    """G of ``agent-j.gG`` (1 for ``agent-j`` and anything else)."""
    m = _AGENT_RE.fullmatch(name)
    return int(m.group(2)) if m and m.group(2) else 1


def format_generations(generations: dict[int, int]) -> str:
    """A certificate's organizational unit for `generations` (id -> G, those >= 2)."""
    items = sorted((j, g) for j, g in generations.items() if g >= 2)
    return "generations=" + ";".join(f"{j}:{g}" for j, g in items)


def _generations(cert: Any) -> dict[int, int]:
    from cryptography.x509.oid import NameOID

    out: dict[int, int] = {}
    for attr in cert.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME):
        m = GENERATIONS_RE.match(str(attr.value))
        if m and m.group(1):
            for item in m.group(1).split(";"):
                j, g = item.split(":")
                out[int(j)] = int(g)
    return out


def _check_dates(cert: Any, flag: str, path: Path, now: Any) -> None:
    """A certificate outside its validity period, in one line naming the file and dates."""
    start, end = cert.not_valid_before_utc, cert.not_valid_after_utc
    period = f"valid from {start:%Y-%m-%d %H:%M} to {end:%Y-%m-%d %H:%M} UTC"
    if now < start:
        raise CredentialError(
            flag, str(path), f"not yet valid ({period}; now {now:%Y-%m-%d %H:%M})"
        )
    if now > end:
        raise CredentialError(
            flag,
            str(path),
            f"expired ({period}; now {now:%Y-%m-%d %H:%M}): make new ones with `skycell "
            "credentials init DIR --force` (or `credentials revoke DIR agent-J` for one member)",
        )


def security_bytes(sender: int, secure: bool) -> int:
    """Bytes security adds to one telemetry put of `sender` on the wire: the TLS record, the
    ``/{sender}`` suffix of its key and the framing byte that suffix costs (0 with security
    off)."""
    return TLS_RECORD_BYTES + 1 + len(str(sender)) + KEY_FRAMING_BYTES if secure else 0


@dataclass(frozen=True)
class Credentials:
    """One member's credential files: the swarm's CA certificate, its own certificate and its
    private key (PEM). `name` is the certificate's common name; `agents` the swarm size the
    CA was made for (its subject says ``agents=N``)."""

    ca: Path
    cert: Path
    key: Path
    name: str
    agents: int
    # agent id -> the generation of its identity in force (those >= 2), as this certificate
    # records it (`credentials revoke` re-issues every member's with the record): the hub's
    # access control names only that one, an agent's names it and the next GENERATIONS_AHEAD
    generations: dict[int, int] = field(default_factory=dict)

    @classmethod
    def load(cls, ca: str | Path, cert: str | Path, key: str | Path) -> Credentials:
        """Reads and checks one member's files: each a PEM of its kind, the key the
        certificate's, the certificate issued by the CA, both within their validity dates,
        a common name of the swarm's. Every refusal is one line naming the flag and file."""
        import datetime

        from cryptography import x509
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives.serialization import load_pem_private_key

        paths = {"--ca": Path(ca), "--cert": Path(cert), "--key": Path(key)}
        data = {}
        for flag, p in paths.items():
            try:
                data[flag] = p.read_bytes()
            except OSError as exc:
                raise CredentialError(flag, str(p), f"cannot read it ({exc.strerror})") from None
        try:
            ca_cert = x509.load_pem_x509_certificate(data["--ca"])
            own = x509.load_pem_x509_certificate(data["--cert"])
        except ValueError as exc:
            raise CredentialError("--ca/--cert", None, f"not a PEM certificate ({exc})") from None
        try:
            priv = load_pem_private_key(data["--key"], password=None)
        except (ValueError, TypeError) as exc:
            raise CredentialError("--key", str(paths["--key"]), f"not a PEM key ({exc})") from None
        if priv.public_key().public_numbers() != own.public_key().public_numbers():
            raise CredentialError("--key", str(paths["--key"]), "not the key of --cert")
        try:  # the CA's signature, not only its name: every swarm's CA has the same name
            own.verify_directly_issued_by(ca_cert)
        except (ValueError, TypeError, InvalidSignature):
            raise CredentialError("--cert", str(paths["--cert"]), "not issued by --ca") from None
        now = datetime.datetime.now(datetime.UTC)
        _check_dates(ca_cert, "--ca", paths["--ca"], now)
        _check_dates(own, "--cert", paths["--cert"], now)
        name = _common_name(own)
        m = SWARM_SIZE_RE.search(ca_cert.subject.rfc4514_string())
        if m is None:
            raise CredentialError(
                "--ca",
                str(paths["--ca"]),
                "its subject does not say agents=N (make credentials with "
                "`skycell credentials init`)",
            )
        if name != HUB_NAME and agent_id_of(name) is None:
            raise CredentialError(
                "--cert",
                str(paths["--cert"]),
                f"common name {name!r}; allowed: hub, agent-J or agent-J.gG",
            )
        gens = _generations(own)
        return cls(paths["--ca"], paths["--cert"], paths["--key"], name, int(m.group(1)), gens)

    @classmethod
    def from_dir(cls, folder: str | Path, name: str) -> Credentials:
        """``DIR/ca.pem``, ``DIR/NAME.pem``, ``DIR/NAME.key`` (the layout of
        tools/swarm/credentials.py)."""
        d = Path(folder)
        return cls.load(d / "ca.pem", d / f"{name}.pem", d / f"{name}.key")

    @property
    def agent_id(self) -> int | None:
        return agent_id_of(self.name)

    def tls(self) -> dict[str, Any]:
        """`transport/link/tls`: this member's key and certificate on both sides of a link,
        mutual authentication against the swarm's CA. Host names are not checked
        (`verify_name_on_connect: false`): a member's identity is its certificate's common
        name, which the access control checks on every message, and agents reach each other
        at addresses nobody knows when the certificates are made."""
        k, c = str(self.key.resolve()), str(self.cert.resolve())
        return {
            "root_ca_certificate": str(self.ca.resolve()),
            "listen_private_key": k,
            "listen_certificate": c,
            "connect_private_key": k,
            "connect_certificate": c,
            "enable_mtls": True,
            "verify_name_on_connect": False,
        }


def _common_name(cert: Any) -> str:
    from cryptography.x509.oid import NameOID

    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not attrs:
        raise CredentialError("--cert", None, "the certificate has no common name")
    return str(attrs[0].value)


# ---- access control -----------------------------------------------------------------------
class _Acl:
    """Builds one session's `access_control` section: subjects by common name, rules, and a
    policy per (rules, subject). `aliases`: a name's subject matches these common names
    instead (a peer's generations, `peer_names`)."""

    def __init__(self, aliases: dict[str, list[str]] | None = None) -> None:
        self.rules: list[dict[str, Any]] = []
        self.subjects: dict[str, dict[str, Any]] = {}
        self.policies: list[dict[str, Any]] = []
        self.aliases = aliases or {}

    def subject(self, name: str) -> str:
        sid = f"cn-{name}"
        names = self.aliases.get(name, [name])
        self.subjects.setdefault(sid, {"id": sid, "cert_common_names": names})
        return sid

    def allow(self, names: list[str], messages: list[str], flows: list[str], kes: list[str]):
        rid = f"r{len(self.rules)}"
        self.rules.append(
            {
                "id": rid,
                "messages": messages,
                "flows": flows,
                "permission": "allow",
                "key_exprs": kes,
            }
        )
        self.policies.append({"rules": [rid], "subjects": [self.subject(n) for n in names]})

    def config(self) -> dict[str, Any]:
        return {
            "enabled": True,
            "default_permission": "deny",
            "rules": self.rules,
            "subjects": list(self.subjects.values()),
            "policies": self.policies,
        }


# what a session may send a member besides data: declarations, queries and their replies
# (their key expressions are wildcards the receiver's ingress checks)
NON_DATA = [m for m in ALL_MESSAGES if m not in ("put", "delete", "liveliness_token")]


def _egress(acl: _Acl, members: list[str], keys: Keys) -> None:
    # declarations and queries to members only; data goes by `_egress_data`, recipient by
    # recipient
    acl.allow(members, NON_DATA, ["egress"], [f"{keys.prefix}/**"])


def _egress_data(acl: _Acl, name: str, puts: list[str], tokens: list[str]) -> None:
    """What this session may put to member `name` and which tokens it may show it: exactly
    what `name`'s own ingress accepts from this session. The receiver's check is the one that
    counts; this one keeps a put from leaving towards a member it is not for, even where Zenoh
    routes it there (a new link before its declarations are known: docs/ZENOH.md,
    "Security", egress), so a member that drops its own access control reads nothing of
    another's (agent 2's Join reached agent 3's holder once that way)."""
    acl.allow([name], ["put"], ["egress"], puts)
    acl.allow([name], ["liveliness_token"], ["egress"], tokens)


def hub_acl(
    keys: Keys, n_agents: int, router: bool, generations: dict[int, int] | None = None
) -> dict[str, Any]:
    """The hub's access control: what each agent-j may send it (and, as a router, what it
    forwards): its own join/leave, action, reports, telemetry and token; what it may read:
    its observation, the Welcomes, End, telemetry addressed to it, the tokens. Agent j is
    known by the common name of its generation in force (`generations`, id -> G; 1 where
    absent): a revoked generation's certificate matches no rule, so nothing of it enters."""
    p = keys.prefix
    acl = _Acl()
    gens = generations or {}
    agents = [agent_name(j, gens.get(j, 1)) for j in range(n_agents)]
    _egress(acl, agents, keys)
    for j, name in enumerate(agents):
        puts = [keys.obs(j), keys.welcome(str(j)), keys.end()]
        tokens = [keys.hub_live()]
        if router:  # it forwards agent j its telemetry and the others' tokens
            puts.append(keys.telemetry_for(j))
            tokens.append(keys.all_live())
        _egress_data(acl, name, puts, tokens)
        acl.allow(
            [name],
            ["put"],
            ["ingress"],
            [keys.join_as(j), keys.action(j), keys.report(j), f"{p}/t/*/{j}"],
        )
        acl.allow([name], ["liveliness_token"], ["ingress"], [keys.live(j)])
        acl.allow(
            [name],
            ["declare_subscriber"],
            ["ingress"],
            [keys.obs(j), keys.welcome(str(j)), keys.end(), f"{p}/t/{j}/*"],
        )
    reads = ["declare_liveliness_subscriber", "liveliness_query", "reply"]
    acl.allow(agents, reads, ["ingress"], [keys.hub_live(), keys.all_live()])
    return acl.config()


def peer_names(m: int, generations: dict[int, int] | None = None) -> list[str]:
    """The common names an agent accepts for its peer m: m's generation in force (as the
    agent's own certificate records it; 1 where absent) and the next GENERATIONS_AHEAD, never
    an earlier one."""
    g = (generations or {}).get(m, 1)
    return [agent_name(m, x) for x in range(g, g + GENERATIONS_AHEAD + 1)]


def agent_acl(
    keys: Keys, j: int, n_agents: int, router: bool, generations: dict[int, int] | None = None
) -> dict[str, Any]:
    """Agent j's access control: from the hub its own observation, the Welcomes, End and the
    hub's token (and, behind a router, the telemetry for j and the others' tokens, which the
    router already checked); from agent-m directly (peer mode) only telemetry for j from m
    and m's token, m known by `peer_names(m, generations)`."""
    p = keys.prefix
    gens = generations or {}
    peers = {agent_name(m, gens.get(m, 1)): peer_names(m, gens) for m in range(n_agents) if m != j}
    others = list(peers)
    acl = _Acl(peers)
    _egress(acl, [HUB_NAME, *([] if router else others)], keys)
    # to the hub: its join and leave, action, reports, its token and its telemetry (which a
    # router hub forwards; a peer-mode hub subscribes to none, so none leaves towards it)
    to_hub = [keys.join_as(j), keys.action(j), keys.report(j), f"{p}/t/*/{j}"]
    _egress_data(acl, HUB_NAME, to_hub, [keys.live(j)])
    if not router:  # to peer m: the telemetry for m, and its token
        for m in range(n_agents):
            if m != j:
                name = agent_name(m, gens.get(m, 1))
                _egress_data(acl, name, [keys.telemetry_from(m, j)], [keys.live(j)])
    hub_puts = [keys.obs(j), keys.welcome(str(j)), keys.end()]
    hub_tokens = [keys.hub_live()]
    if router:
        hub_puts.append(f"{p}/t/{j}/*")
        hub_tokens.append(keys.all_live())
    acl.allow([HUB_NAME], ["put"], ["ingress"], hub_puts)
    acl.allow([HUB_NAME], ["liveliness_token"], ["ingress"], hub_tokens)
    acl.allow([HUB_NAME], READS, ["ingress"], [f"{p}/**"])
    if not router:
        for m in range(n_agents):
            if m == j:
                continue
            name = agent_name(m, gens.get(m, 1))
            acl.allow([name], ["put"], ["ingress"], [keys.telemetry_from(j, m)])
            acl.allow([name], ["liveliness_token"], ["ingress"], [keys.live(m)])
            acl.allow([name], ["declare_subscriber"], ["ingress"], [f"{p}/t/{m}/*"])
        if others:
            reads = ["declare_liveliness_subscriber", "liveliness_query", "reply"]
            acl.allow(others, reads, ["ingress"], [keys.hub_live(), keys.all_live()])
    return acl.config()


def session_security(creds: Credentials, keys: Keys, n_agents: int, router: bool) -> dict:
    """``{"tls": ..., "access_control": ...}`` for `zenoh_config` (hub or agent by the
    certificate's name)."""
    j = creds.agent_id
    if n_agents > creds.agents:
        raise CredentialError(
            "--ca",
            str(creds.ca),
            f"made for {creds.agents} agents, this swarm has {n_agents} "
            f"(`skycell credentials init DIR --agents {n_agents}`)",
        )
    if j is None:
        acl = hub_acl(keys, n_agents, router, creds.generations)
    else:
        if j >= n_agents:
            raise CredentialError("--cert", str(creds.cert), f"agent-{j}: the swarm has {n_agents}")
        acl = agent_acl(keys, j, n_agents, router, creds.generations)
    return {"tls": creds.tls(), "access_control": acl}


def check_endpoints(endpoints: list[str], secure: bool, flag: str) -> None:
    """Secure sessions use tls/ endpoints only, insecure ones anything but tls/."""
    for e in endpoints:
        proto = e.split("/", 1)[0]
        if secure and proto != "tls":
            raise CredentialError(
                flag, e, "with credentials every endpoint is tls/HOST:PORT (or give --insecure)"
            )
        if not secure and proto == "tls":
            raise CredentialError(flag, e, "a tls/ endpoint needs --ca, --cert and --key")


def from_args(args: Any) -> Credentials | None:
    """The credentials of `skycell hub`/`agent`'s --ca, --cert and --key, or None with
    --insecure. Secure is the default: neither given is an error that says what to do."""
    given = [f for f in ("ca", "cert", "key") if getattr(args, f, None)]
    if getattr(args, "insecure", False):
        if given:
            raise CredentialError(
                f"--{given[0]}", getattr(args, given[0]), "conflicts with --insecure"
            )
        return None
    if len(given) != 3:
        missing = [f"--{f}" for f in ("ca", "cert", "key") if f not in given]
        raise CredentialError(
            " ".join(missing),
            None,
            "a swarm is secure by default: give --ca, --cert and --key (made by `skycell "
            "credentials init DIR`), or --insecure for a swarm anyone on the network can join",
        )
    return Credentials.load(args.ca, args.cert, args.key)


def insecure_warning(who: str) -> str:
    """The line `skycell hub`, `agent` and `up` print on stderr when started with --insecure
    (docs/ZENOH.md, "Security")."""
    return (
        f"skycell {who}: WARNING: --insecure: plain TCP, no TLS, no access control: anyone who "
        "reaches the port can read every message and speak for any member (a forged End stops "
        "the run; the summary says security 'off'). Only on a network you trust; drop "
        "--insecure for mutual TLS"
    )


def default_endpoint(endpoint: str, secure: bool) -> str:
    """A built-in default endpoint (tcp/...) in the protocol the session speaks."""
    return "tls/" + endpoint.split("/", 1)[1] if secure else endpoint
