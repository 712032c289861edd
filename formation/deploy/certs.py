"""Identities of a secure run: a certificate authority and one key and certificate per process.

Floor 5 (the application). ``formation certs DIR [SCENARIO]`` mints, with the
``cryptography`` package::

    DIR/ca.pem                       the CA certificate every process trusts
    DIR/<name>.pem, DIR/<name>.key   one per identity (see bus.security.identities)

Every key is an ECDSA P-256 key in PKCS#8 PEM, written with mode 0600; every
certificate is signed by the CA, its common name is the identity's name (what
the access-control lists match, ``cert_common_names``), its subject
alternative names cover ``localhost``, 127.0.0.1, ::1, the identity's name and
every ``--host`` given (container names, machines' names), and it serves
both as a TLS server and a TLS client certificate (a peer does both). The CA's
own key is not kept unless ``ca_key`` names a file for it: without it no new
identity can be signed, so rotation is minting a new directory (``--force``)
and handing it out again.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import subprocess
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from bus.security import identities

__all__ = ["CertError", "Minted", "expiry", "mint", "unignored_in_git"]

#: How long the certificates are valid unless asked otherwise [days].
DEFAULT_DAYS = 365


class CertError(RuntimeError):
    """Minting refused or failed; the message is one line naming the cause."""


@dataclass(frozen=True)
class Minted:
    directory: Path
    names: tuple[str, ...]
    not_after: dt.datetime


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write(path: Path, data: bytes, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)  # also when the file existed with other bits (--force)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _sans(name: str, hosts: Iterable[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    seen: set[str] = set()
    for host in ["localhost", "127.0.0.1", "::1", name, *hosts]:
        if host in seen:
            continue
        seen.add(host)
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            out.append(x509.DNSName(host))
    return out


def mint(directory: Path, n_agents: int, *, hosts: Sequence[str] = (), days: int = DEFAULT_DAYS,
         force: bool = False, ca_key: Path | None = None, now: dt.datetime | None = None) -> Minted:
    """Write the CA and every identity of a team of ``n_agents`` robots into ``directory``.

    Raises
    ------
    CertError
        When a file to write exists and ``force`` is false (nothing is written
        then), a host name is empty, or ``days`` is not positive.
    """
    if days <= 0:
        raise CertError(f"--days must be positive, got {days}")
    for host in hosts:
        if not host or host != host.strip() or "," in host:
            raise CertError(f"--host {host!r} is not a host name or address")
    names = identities(n_agents)
    files = [directory / "ca.pem", *(directory / f"{n}{ext}" for n in names for ext in (".pem", ".key"))]
    if ca_key is not None:
        files.append(ca_key)
    existing = [f for f in files if f.exists()]
    if existing and not force:
        raise CertError(f"{existing[0]} exists ({len(existing)} of the files to write do): "
                        "give --force to mint new identities over them")
    directory.mkdir(parents=True, exist_ok=True)
    start = (now or dt.datetime.now(dt.UTC)).replace(microsecond=0) - dt.timedelta(minutes=5)
    end = start + dt.timedelta(days=days)

    ca = _key()
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "zenoh-formation CA"),
                         x509.NameAttribute(NameOID.ORGANIZATION_NAME, "zenoh-formation")])
    ca_cert = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
               .public_key(ca.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(start).not_valid_after(end)
               .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                            content_commitment=False, key_encipherment=False,
                                            data_encipherment=False, key_agreement=False,
                                            encipher_only=False, decipher_only=False), critical=True)
               .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca.public_key()), critical=False)
               .sign(ca, hashes.SHA256()))
    _write(directory / "ca.pem", ca_cert.public_bytes(serialization.Encoding.PEM), 0o644)
    if ca_key is not None:
        _write(ca_key, _key_pem(ca), 0o600)
    for name in names:
        key = _key()
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name),
                                         x509.NameAttribute(NameOID.ORGANIZATION_NAME, "zenoh-formation")]))
                .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=False, key_cert_sign=False,
                                             crl_sign=False, content_commitment=False, data_encipherment=False,
                                             key_agreement=True, encipher_only=False, decipher_only=False),
                               critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.SubjectAlternativeName(_sans(name, hosts)), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.public_key()), critical=False)
                .sign(ca, hashes.SHA256()))
        _write(directory / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM), 0o644)
        _write(directory / f"{name}.key", _key_pem(key), 0o600)
    return Minted(directory, names, end)


def unignored_in_git(paths: Iterable[Path]) -> tuple[Path, list[Path]] | None:
    """``(work tree, the paths of it git does not ignore)`` when some of ``paths`` would show in ``git status``.

    None when none would: outside any git work tree, every one ignored, or no ``git`` to ask.
    """
    paths = [Path(p).resolve() for p in paths]
    if not paths:
        return None
    try:
        top = subprocess.run(["git", "-C", str(paths[0].parent), "rev-parse", "--show-toplevel"],
                             capture_output=True, text=True, timeout=10)
        if top.returncode != 0:
            return None
        tree = Path(top.stdout.strip())
        inside = [p for p in paths if p.is_relative_to(tree)]
        if not inside:
            return None
        ignored = subprocess.run(["git", "-C", str(tree), "check-ignore", "--stdin"], input="\n".join(
            str(p) for p in inside), capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if ignored.returncode not in (0, 1):  # 0: some ignored, 1: none
        return None
    shown = {Path(line).resolve() for line in ignored.stdout.splitlines() if line}
    exposed = [p for p in inside if p not in shown]
    return (tree, exposed) if exposed else None


def expiry(path: Path) -> dt.datetime:
    """When the certificate in ``path`` stops being valid (UTC)."""
    try:
        cert = x509.load_pem_x509_certificate(path.read_bytes())
    except (OSError, ValueError) as exc:
        raise CertError(f"{path}: not a PEM certificate ({exc})") from exc
    return cert.not_valid_after_utc
