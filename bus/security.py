"""Secure mode: every session mutually authenticated by its own certificate, with its own access-control list.

Floor 3 (contract and plumbing). ``--secure DIR`` (a directory written by
``formation certs``) makes a process open its Zenoh session with

- TLS links only (``transport/link/protocols: ["tls"]``), its own key and
  certificate for both ends of a link, ``DIR/ca.pem`` as the only root, and
  mutual TLS (``enable_mtls``): a peer without a certificate of that CA is
  refused at the handshake. Names are not verified on connect
  (``verify_name_on_connect: false``): peers dial each other at addresses
  learnt by gossip (a container's IP), which no certificate can list in
  advance; who the peer is comes from its certificate instead, which the CA
  signed and the access-control list checks by common name;
- an access-control list of its own (:func:`acl`) with
  ``default_permission: "deny"``, generated from the scenario: Zenoh's ACL
  cannot change while the session lives, so it covers every graph of the
  schedule at once. In peer mode every process enforces its own list (links
  are direct; no third peer filters for it).

What each identity may do, as seen by the receiving process (ingress; a
process sends what its own code sends, egress is allowed to every identity of
the run):

==============  ===========================================================
identity        may
==============  ===========================================================
orchestrator    put ``schedule``, ``control``, ``faults``; serve ``run/*``,
                ``scenario``, ``panel``, ``status``; subscribe to everything
                (it takes the ticks, the truth, FDI events and, for a
                live view, the estimates); query every status, the
                estimates and every process's ``record/<role>`` (the
                records, at the end)
world           put ``world/**``; serve ``world/pose/*``, ``world/proximity/*``,
                ``world/status``, ``record/world``; subscribe to and query every ``cmd``
agent-i         put ``agent/i/estimate`` (taken only by the robots that ever
                receive from i), ``agent/i/cmd`` (the world) and
                ``agent/i/fdi`` (the orchestrator and observers); serve
                ``agent/i/estimate``, ``agent/i/cmd``, ``agent/i/status``,
                ``record/agent/i``; subscribe to and
                query the estimates it ever receives, its own pose and
                proximity
panel           query ``panel``, ``status`` and ``scenario`` on the orchestrator
observer        subscribe to everything; query ``status``, ``scenario``,
                ``agent/*/status``, ``world/status``; put nothing
==============  ===========================================================

Every identity but the panel and the observer declares liveliness tokens,
each only under its own role (``alive/agent/3`` only from ``agent-3``); anyone
of the run may watch the tokens. Keys are written ``<ns>/...``.

Carried accusations (``[resilience]`` blocklist): the access-control list
binds an estimate to its sender, not what the estimate carries on for other
robots. Every robot signs the accusations it originates with the private key
of its identity (:class:`AccusationSigner`, over (namespace, accuser, accused,
step)); the signatures travel with the accusations and the accusers'
certificates in the estimate's ``res`` field, and every receiver checks them
against the CA (:class:`AccusationVerifier`) before the pure detector sees
them: a liar cannot make up an accusation in an honest robot's name. The FDI
announcements of a team with the quorum (``agents.fdi``) are signed and
checked the same way, with the same keys, under another tag (their
signatures and announcers' certificates travel in the estimate's ``fdi``
field).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import os
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.utils import decode_dss_signature, encode_dss_signature
from cryptography.x509.oid import NameOID

from bus import keys
from experiment.scenario import Scenario

__all__ = [
    "OBSERVER",
    "AccusationSigner",
    "AccusationVerifier",
    "accusation_message",
    "ORCHESTRATOR",
    "PANEL",
    "WORLD",
    "SecurityError",
    "TlsIdentity",
    "acl",
    "agent_identity",
    "bootstrap_acl",
    "identities",
    "receivers",
    "receivers_from_links",
]

ORCHESTRATOR: Final = "orchestrator"
WORLD: Final = "world"
PANEL: Final = "panel"
OBSERVER: Final = "observer"

#: Every message type Zenoh's access control knows.
ALL_MESSAGES: Final = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                       "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


class SecurityError(ValueError):
    """A secure-mode setting is missing or wrong; the message names the file or the identity."""


def agent_identity(i: int) -> str:
    """Robot ``i``'s identity: ``"agent-3"``."""
    return "agent-" + str(int(i))


def identities(n_agents: int) -> tuple[str, ...]:
    """Every identity of a team of ``n_agents`` robots, in the order certificates are minted."""
    if n_agents < 1:
        raise SecurityError(f"a team needs at least one robot, got {n_agents}")
    return (ORCHESTRATOR, WORLD, *(agent_identity(i) for i in range(1, n_agents + 1)), PANEL, OBSERVER)


@dataclass(frozen=True)
class TlsIdentity:
    """One identity's files in a ``formation certs`` directory."""

    directory: Path
    name: str

    @property
    def ca(self) -> Path:
        return self.directory / "ca.pem"

    @property
    def certificate(self) -> Path:
        return self.directory / f"{self.name}.pem"

    @property
    def key(self) -> Path:
        return self.directory / f"{self.name}.key"

    def check(self) -> None:
        """Raise :class:`SecurityError` naming the first file that is missing or unreadable."""
        for path in (self.ca, self.certificate, self.key):
            if not path.is_file():
                raise SecurityError(f"--secure {self.directory}: no {path.name} (the identity {self.name!r}; "
                                    "mint the directory with `formation certs`)")
            if not os.access(path, os.R_OK):
                raise SecurityError(f"--secure {self.directory}: {path.name} is not readable by this user")

    def tls(self) -> dict[str, Any]:
        """The ``transport/link/tls`` section of this identity's Zenoh config."""
        self.check()
        ca, cert, key = (str(p.resolve()) for p in (self.ca, self.certificate, self.key))
        return {"root_ca_certificate": ca, "listen_certificate": cert, "listen_private_key": key,
                "connect_certificate": cert, "connect_private_key": key, "enable_mtls": True,
                "verify_name_on_connect": False}


def receivers_from_links(n_agents: int, links: Iterable[tuple[int, int]]) -> dict[int, frozenset[int]]:
    """``{i: robots that ever receive i's estimate}`` from ``(receiver, sender)`` pairs."""
    out: dict[int, set[int]] = {i: set() for i in range(1, n_agents + 1)}
    for receiver, sender in links:
        out[sender].add(receiver)
    return {i: frozenset(v) for i, v in out.items()}


def receivers(sc: Scenario) -> dict[int, frozenset[int]]:
    """``{i: robots that ever receive i's estimate}`` over every graph of the scenario's schedule.

    Live faults only ever drop links (a panel cannot add one), so this covers a
    whole run, panel included.
    """
    links = {(r, s) for _start, _end, state in sc.windows() for r in range(1, sc.n_agents + 1)
             for s in state.graph.neighbours(r)}
    return receivers_from_links(sc.n_agents, links)


def bootstrap_acl(namespace: str) -> dict[str, Any]:
    """The list of a session that only fetches the scenario (``<ns>/scenario``) from the orchestrator.

    A process started with no SCENARIO needs the scenario to build its own
    list (:func:`acl`); it asks with this one first, then opens its real session.
    """
    ns = namespace
    rules = [_rule("bootstrap", ("declare_queryable", "reply"), [keys.scenario_key(ns)]),
             _rule("bootstrap-watch", ("liveliness_token",), [keys.token_key(ns, "alive", keys.ORCHESTRATOR_ROLE)]),
             _rule("egress", ALL_MESSAGES, [keys.all_key(ns)], flow="egress")]
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": [{"id": ORCHESTRATOR, "cert_common_names": [ORCHESTRATOR]}],
            "policies": [{"rules": [r["id"] for r in rules], "subjects": [ORCHESTRATOR]}]}


def _rule(rid: str, messages: Iterable[str], key_exprs: Iterable[str], flow: str = "ingress") -> dict[str, Any]:
    return {"id": rid, "messages": list(messages), "flows": [flow], "permission": "allow",
            "key_exprs": sorted(set(key_exprs))}


def acl(identity: str, namespace: str, receivers: Mapping[int, frozenset[int]]) -> dict[str, Any]:
    """The ``access_control`` section of ``identity``'s Zenoh config (module docstring).

    Parameters
    ----------
    identity : str
        Whose list this is (the process that enforces it).
    namespace : str
        The run's namespace.
    receivers : mapping
        ``{i: robots that ever receive robot i's estimate}``, over every graph
        of the schedule (:func:`receivers_from_links`).
    """
    ns = namespace
    n = len(receivers)
    names = identities(n)
    if identity not in names:
        raise SecurityError(f"identity {identity!r} is not one of this run's ({', '.join(names)})")
    senders = {i: frozenset(j for j in receivers if i in receivers[j]) for i in receivers}  # i hears from
    everything = keys.all_key(ns)
    token_roles = {ORCHESTRATOR: keys.ORCHESTRATOR_ROLE, WORLD: keys.WORLD_ROLE,
                   **{agent_identity(i): keys.agent_role(i) for i in receivers}}
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def allow(subject: str, *grants: tuple[Iterable[str], Iterable[str]]) -> None:
        rids = []
        for k, (messages, key_exprs) in enumerate(grants):
            exprs = list(key_exprs)
            if exprs:
                rid = f"{subject}-{k}"
                rules.append(_rule(rid, messages, exprs))
                rids.append(rid)
        if rids:
            policies.append({"rules": rids, "subjects": [subject]})

    # Liveliness: every identity may watch every token; each declares tokens under its own role only.
    watch = (("declare_liveliness_subscriber", "liveliness_query"),
             [keys.token_pattern(ns, s) for s in ("alive", "ready", "done")])

    def own_tokens(subject: str) -> tuple[tuple[str, ...], list[str]]:
        role = token_roles.get(subject)
        return (("liveliness_token",), [] if role is None else
                [keys.token_key(ns, s, role) for s in ("alive", "ready", "done")])

    serve = ("declare_queryable", "reply")
    if identity.startswith("agent-"):
        i = int(identity.split("-", 1)[1])
        me_estimate = keys.estimate_key(ns, i)
        for j in receivers:
            if j == i:
                continue
            grants: list[tuple[Iterable[str], Iterable[str]]] = [watch, own_tokens(agent_identity(j))]
            if j in senders[i]:  # i takes j's estimates, live or by query
                grants.append((("put", *serve), [keys.estimate_key(ns, j)]))
            if j in receivers[i]:  # j takes i's estimates
                grants.append((("declare_subscriber", "query"), [me_estimate]))
            allow(agent_identity(j), *grants)
        allow(WORLD, watch, own_tokens(WORLD),
              (("put", *serve), [keys.pose_key(ns, i), keys.proximity_key(ns, i)]),
              (("declare_subscriber", "query"), [keys.cmd_key(ns, i)]))
        allow(ORCHESTRATOR, watch, own_tokens(ORCHESTRATOR),
              (("put",), [keys.schedule_key(ns), keys.control_key(ns)]),
              (serve, [keys.run_key(ns), keys.scenario_key(ns)]),
              (("declare_subscriber",), [everything]),
              (("query",), [me_estimate, keys.estimate_pattern(ns), keys.status_key(ns, i), keys.status_pattern(ns),
                            keys.record_key(ns, keys.agent_role(i))]))
        allow(OBSERVER, watch, (("declare_subscriber",), [everything]),
              (("query",), [keys.status_key(ns, i), keys.status_pattern(ns)]))
        allow(PANEL, watch)
    elif identity == WORLD:
        for i in receivers:
            allow(agent_identity(i), watch, own_tokens(agent_identity(i)),
                  (("put", *serve), [keys.cmd_key(ns, i)]),
                  (("declare_subscriber", "query"), [keys.pose_key(ns, i), keys.proximity_key(ns, i)]))
        allow(ORCHESTRATOR, watch, own_tokens(ORCHESTRATOR),
              (("put",), [keys.schedule_key(ns), keys.control_key(ns)]),
              (serve, [keys.run_key(ns), keys.scenario_key(ns)]),
              (("declare_subscriber",), [everything]),
              (("query",), [keys.world_status_key(ns), keys.record_key(ns, keys.WORLD_ROLE)]))
        allow(OBSERVER, watch, (("declare_subscriber",), [everything]), (("query",), [keys.world_status_key(ns)]))
        allow(PANEL, watch)
    elif identity == ORCHESTRATOR:
        for i in receivers:
            allow(agent_identity(i), watch, own_tokens(agent_identity(i)),
                  (("put", *serve), [keys.estimate_key(ns, i), keys.cmd_key(ns, i), keys.status_key(ns, i),
                                     keys.fdi_key(ns, i), keys.record_key(ns, keys.agent_role(i))]),
                  (("query",), [keys.run_key(ns), keys.scenario_key(ns)]),
                  (("declare_subscriber",), [keys.schedule_key(ns), keys.control_key(ns)]))
        allow(WORLD, watch, own_tokens(WORLD),
              (("put", *serve), [keys.world_pattern(ns), keys.record_key(ns, keys.WORLD_ROLE)]),
              (("query",), [keys.run_key(ns), keys.scenario_key(ns)]),
              (("declare_subscriber",), [keys.schedule_key(ns), keys.control_key(ns)]))
        allow(PANEL, watch, (("query",), [keys.panel_key(ns), keys.orchestrator_status_key(ns),
                                          keys.scenario_key(ns)]),
              (("declare_subscriber",), [keys.control_key(ns)]))  # the live panel sees the run's stop
        allow(OBSERVER, watch, (("declare_subscriber",), [everything]),
              (("query",), [keys.orchestrator_status_key(ns), keys.scenario_key(ns)]))
    elif identity in (PANEL, OBSERVER):
        allow(ORCHESTRATOR, watch, own_tokens(ORCHESTRATOR),
              (serve, [keys.panel_key(ns), keys.orchestrator_status_key(ns)]),
              (("put",), [keys.schedule_key(ns), keys.control_key(ns), keys.faults_key(ns)]))
        if identity == OBSERVER:  # it reads everyone
            allow(WORLD, watch, own_tokens(WORLD),
                  (("put", *serve), [keys.world_pattern(ns)]))
            for i in receivers:
                allow(agent_identity(i), watch, own_tokens(agent_identity(i)),
                      (("put", *serve), [keys.estimate_key(ns, i), keys.cmd_key(ns, i), keys.status_key(ns, i),
                                         keys.fdi_key(ns, i)]))
    # Egress: what this process sends goes to any identity of the run (the receiver's list decides).
    rules.append(_rule("egress", ALL_MESSAGES, [everything], flow="egress"))
    policies.append({"rules": ["egress"], "subjects": [s for s in names]})
    subjects = [{"id": s, "cert_common_names": [s]} for s in names]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ---------------------------------------------------------------------- signed accusations

#: What a robot signs for its accusation of ``accused`` at ``step`` (1-based ids): a domain tag, the run's
#: namespace (a signature of another run is worth nothing here) and the three numbers.
_ACCUSATION_TAG: Final = b"zenoh-formation accusation v1\0"

_ECDSA: Final = ec.ECDSA(hashes.SHA256())


#: What a robot signs for its FDI announcement of ``target``'s exclusion with effect step ``effect``
#: (``agents.fdi``, with the quorum): another tag, so that no accusation's signature passes for an announcement.
_ANNOUNCEMENT_TAG: Final = b"zenoh-formation fdi announcement v1\0"

_TAGS: Final = {"accusation": _ACCUSATION_TAG, "announcement": _ANNOUNCEMENT_TAG}


def accusation_message(namespace: str, accuser: int, accused: int, step: int, what: str = "accusation") -> bytes:
    """The bytes robot ``accuser`` signs for its accusation (accuser, accused, step) in run ``namespace``; with
    ``what = "announcement"``, for its FDI announcement (announcer, target, effect step)."""
    return _TAGS[what] + namespace.encode() + b"\0" + struct.pack(">qqq", accuser, accused, step)


class AccusationSigner:
    """Signs a robot's own accusations with the private key of its ``--secure`` identity (ECDSA P-256)."""

    def __init__(self, identity: TlsIdentity, namespace: str) -> None:
        identity.check()
        key = serialization.load_pem_private_key(identity.key.read_bytes(), password=None)
        if not isinstance(key, ec.EllipticCurvePrivateKey) or not isinstance(key.curve, ec.SECP256R1):
            raise SecurityError(f"--secure {identity.directory}: {identity.key.name} is not an ECDSA P-256 key "
                                "(mint the directory with `formation certs`)")
        self._key, self.namespace = key, namespace
        self.certificate = x509.load_pem_x509_certificate(identity.certificate.read_bytes()).public_bytes(
            serialization.Encoding.DER)

    def sign(self, accuser: int, accused: int, step: int, what: str = "accusation") -> bytes:
        """The 64-byte signature (r || s) of (accuser, accused, step); ``what = "announcement"``: of an FDI
        announcement (announcer, target, effect step), with the same key."""
        der = self._key.sign(accusation_message(self.namespace, accuser, accused, step, what), _ECDSA)
        r, s = decode_dss_signature(der)
        return r.to_bytes(32, "big") + s.to_bytes(32, "big")


class AccusationVerifier:
    """Checks carried accusations: the accuser's certificate against the run's CA, then the signature.

    A certificate is taken for robot a when the CA signed it, its common name is ``agent-a`` and it is valid
    now; it is checked once (kept by robot, a different one is checked again). :meth:`check` returns None for
    a good signature, else the reason in a few words (what a robot logs once).
    """

    def __init__(self, ca: Path, namespace: str) -> None:
        try:
            self._ca = x509.load_pem_x509_certificate(ca.read_bytes())
        except (OSError, ValueError) as exc:
            raise SecurityError(f"--secure {ca.parent}: {ca.name} is not a readable CA certificate ({exc})") from None
        self.namespace = namespace
        self._keys: dict[int, tuple[bytes, ec.EllipticCurvePublicKey]] = {}  # robot -> its certificate, key
        self._bad_certs: dict[bytes, str] = {}  # sha256 of a refused certificate -> why

    def certificate(self, robot: int) -> bytes | None:
        """Robot ``robot``'s certificate (DER) once one was taken, else None."""
        got = self._keys.get(robot)
        return None if got is None else got[0]

    def add(self, robot: int, der: bytes) -> str | None:
        """Take ``der`` as robot ``robot``'s certificate if the CA signed it for ``agent-<robot>``; the reason
        if not."""
        have = self._keys.get(robot)
        if have is not None and have[0] == der:
            return None
        digest = hashlib.sha256(der).digest()
        if digest in self._bad_certs:
            return self._bad_certs[digest]
        reason = self._check_certificate(robot, der)
        if reason is not None:
            self._bad_certs[digest] = reason
        return reason

    def _check_certificate(self, robot: int, der: bytes) -> str | None:
        try:
            cert = x509.load_der_x509_certificate(der)
        except ValueError:
            return f"robot {robot}'s certificate does not parse"
        try:
            cert.verify_directly_issued_by(self._ca)
        except (ValueError, TypeError, InvalidSignature):
            return f"robot {robot}'s certificate is not signed by the run's CA"
        names = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
        if names != [agent_identity(robot)]:
            return f"the certificate carried for robot {robot} is {', '.join(map(str, names)) or 'unnamed'}'s"
        now = dt.datetime.now(dt.UTC)
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            return f"robot {robot}'s certificate is not valid now"
        key = cert.public_key()
        if not isinstance(key, ec.EllipticCurvePublicKey):
            return f"robot {robot}'s certificate has no ECDSA key"
        self._keys[robot] = (der, key)
        return None

    def check(self, accuser: int, accused: int, step: int, sig: bytes | None, der: bytes | None,
              what: str = "accusation") -> str | None:
        """None if ``sig`` is ``accuser``'s signature of (accuser, accused, step), checked with ``der`` (the
        certificate the estimate carried for it) or the one taken before; else why not. ``what =
        "announcement"``: of an FDI announcement (announcer, target, effect step)."""
        if not sig:
            return "unsigned"
        if der is not None:
            reason = self.add(accuser, der)
            if reason is not None and accuser not in self._keys:
                return reason
        got = self._keys.get(accuser)
        if got is None:
            return f"no certificate of robot {accuser} carried"
        r, s = int.from_bytes(sig[:32], "big"), int.from_bytes(sig[32:], "big")
        try:
            got[1].verify(encode_dss_signature(r, s),
                          accusation_message(self.namespace, accuser, accused, step, what), _ECDSA)
        except InvalidSignature:
            return f"bad signature (not robot {accuser}'s key)"
        return None
