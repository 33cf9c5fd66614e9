"""Certificates for authenticated runs (`--tls DIR`): one certificate authority per swarm, a
certificate for the hub, one per robot host and one for watchers.

A host's certificate names the robots it may speak for in its common name, `robots-<ids>`
(`robots-10-19`); the launcher reads the common names of the host certificates in its
directory and lets each host publish only on its robots' keys (`transport.zenoh.access_control`).
Zenoh checks the certificates (TLS with client certificates); this module only makes and reads
them, with the `cryptography` package.

    DIR/ca.pem, ca.key              the authority (ca.key stays on the launcher's machine)
    DIR/hub.pem, hub.key            the launcher's hub
    DIR/robots-<ids>.pem, .key      a host of those robots
    DIR/watch.pem, watch.key        `gbpswarm watch`: may listen, never publish
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from transport.zenoh import TlsFiles

from ..scenario import format_ids, parse_ids

CA, HUB, WATCH = "ca", "hub", "watch"
HOST_PREFIX = "robots-"
VALID_DAYS = 365
HUB_ADDRESSES = ("localhost", "127.0.0.1")


class CertificateError(ValueError):
    """A certificate directory that cannot serve the run; the message names the file and the fix."""


def host_name(robots) -> str:
    """The common name (and file stem) of the certificate of a host of `robots`."""
    return HOST_PREFIX + format_ids(robots)


def robots_of(common_name: str) -> list[int] | None:
    """The robots a host certificate's common name speaks for, or None if it names no robots."""
    if not common_name.startswith(HOST_PREFIX):
        return None
    try:
        return parse_ids(common_name[len(HOST_PREFIX):]) or None
    except ValueError:
        return None


def _key_file(key: ec.EllipticCurvePrivateKey, path: Path) -> None:
    path.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    path.chmod(0o600)


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "gbpswarm"), x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _builder(common_name: str, issuer: x509.Name, public_key) -> x509.CertificateBuilder:
    now = datetime.datetime.now(datetime.timezone.utc)
    return (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(issuer)
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
    )


def _load_ca(directory: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    try:
        certificate = x509.load_pem_x509_certificate((directory / f"{CA}.pem").read_bytes())
        key = serialization.load_pem_private_key((directory / f"{CA}.key").read_bytes(), password=None)
    except (OSError, ValueError) as error:
        raise CertificateError(
            f"cannot read the authority {directory / (CA + '.pem')} and its key {CA}.key ({error}): make them with"
            f" `gbpswarm certs {directory}`"
        ) from None
    return certificate, key


def make_authority(directory: Path) -> None:
    """A new certificate authority in `directory` (ca.pem, ca.key)."""
    directory.mkdir(parents=True, exist_ok=True)
    key = ec.generate_private_key(ec.SECP256R1())
    name = _name("gbpswarm authority")
    certificate = (
        _builder("gbpswarm authority", name, key.public_key())
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
        .sign(key, hashes.SHA256())
    )
    _key_file(key, directory / f"{CA}.key")
    (directory / f"{CA}.pem").write_bytes(certificate.public_bytes(serialization.Encoding.PEM))


def issue(directory: Path, common_name: str, addresses: tuple[str, ...] = (), into: Path | None = None) -> TlsFiles:
    """A certificate for `common_name` signed by the authority of `directory`, written to `into`
    (default `directory`) as <common_name>.pem and .key. `addresses` are the names and IP
    addresses it may serve on (the hub's); without them it is a client certificate."""
    ca_certificate, ca_key = _load_ca(directory)
    into = into or directory
    key = ec.generate_private_key(ec.SECP256R1())
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if addresses else [])
    builder = (
        _builder(common_name, ca_certificate.subject, key.public_key())
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
    )
    if addresses:
        builder = builder.add_extension(x509.SubjectAlternativeName([_alternative_name(a) for a in addresses]), critical=False)
    certificate = builder.sign(ca_key, hashes.SHA256())
    _key_file(key, into / f"{common_name}.key")
    (into / f"{common_name}.pem").write_bytes(certificate.public_bytes(serialization.Encoding.PEM))
    return TlsFiles(directory / f"{CA}.pem", into / f"{common_name}.pem", into / f"{common_name}.key")


def _alternative_name(address: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(address))
    except ValueError:
        return x509.DNSName(address)


def make_certificates(directory: Path, hosts: list[list[int]], hub_addresses: tuple[str, ...] = ()) -> list[Path]:
    """The authority (unless `directory` has one), the hub's certificate for loopback and
    `hub_addresses`, the watchers' and one per host of `hosts`; the files written."""
    written = []
    if not (directory / f"{CA}.pem").exists():
        make_authority(directory)
        written = [directory / f"{CA}.pem", directory / f"{CA}.key"]
    files = [issue(directory, HUB, HUB_ADDRESSES + tuple(hub_addresses)), issue(directory, WATCH)]
    files += [issue(directory, host_name(robots)) for robots in hosts]
    return written + [path for tls in files for path in (tls.certificate, tls.key)]


def common_name(path: Path) -> str:
    try:
        certificate = x509.load_pem_x509_certificate(path.read_bytes())
    except (OSError, ValueError) as error:
        raise CertificateError(f"{path} is not a PEM certificate ({error})") from None
    names = certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


def host_certificates(directory: Path) -> dict[str, list[int]]:
    """Common name -> robots of every host certificate (`robots-*.pem`) in `directory`."""
    hosts = {}
    for path in sorted(directory.glob(f"{HOST_PREFIX}*.pem")):
        name = common_name(path)
        robots = robots_of(name)
        if robots is None:
            raise CertificateError(f"{path} names no robots (common name {name!r}): a host's is robots-<ids>, e.g. robots-10-19")
        hosts[name] = robots
    return hosts


def certificate_files(directory: Path, name: str) -> TlsFiles:
    """The files of the certificate `name` (hub, watch or a host's) in `directory`, which must exist."""
    files = TlsFiles(directory / f"{CA}.pem", directory / f"{name}.pem", directory / f"{name}.key")
    missing = [path.name for path in (files.ca, files.certificate, files.key) if not path.is_file()]
    if missing:
        robots = robots_of(name)
        make = f"make them with `gbpswarm certs {directory}`"
        if robots:
            make = (f"make them with `gbpswarm certs DIR --hosts {format_ids(robots)}` where the authority is, and copy"
                    f" ca.pem, {name}.pem and {name}.key here")
        raise CertificateError(f"{directory} has no {', '.join(missing)}: {make}")
    return files


@dataclass
class LaunchCertificates:
    """What a launcher with `--tls DIR` needs: its hub's files, the host subjects the access
    control admits, and the certificates of its local hosts (minted for the run, in a private
    temporary directory, when DIR holds none for their robots and has the authority's key)."""

    hub: TlsFiles
    hosts: dict[str, list[int]]
    local: dict[tuple[int, ...], TlsFiles]
    minted: tempfile.TemporaryDirectory | None = None

    def close(self) -> None:
        if self.minted is not None:
            self.minted.cleanup()


def launch_certificates(directory: Path, local_hosts: list[list[int]]) -> LaunchCertificates:
    hub = certificate_files(directory, HUB)
    hosts = host_certificates(directory) | {host_name(robots): list(robots) for robots in local_hosts}
    speaker: dict[int, str] = {}
    for name, robots in sorted(hosts.items()):
        for robot in robots:
            if robot in speaker:
                raise CertificateError(
                    f"robot {robot} is named by two host certificates, {speaker[robot]} and {name}: a robot has one"
                    f" host; remove from {directory} the certificate of the grouping this run does not use"
                )
            speaker[robot] = name
    certificates = LaunchCertificates(hub, hosts, {})
    for robots in local_hosts:
        name = host_name(robots)
        if (directory / f"{name}.pem").is_file():
            certificates.local[tuple(robots)] = certificate_files(directory, name)
            continue
        if certificates.minted is None:
            certificates.minted = tempfile.TemporaryDirectory(prefix="gbpswarm-certs-")
            os.chmod(certificates.minted.name, 0o700)
        certificates.local[tuple(robots)] = issue(directory, name, into=Path(certificates.minted.name))
    return certificates
