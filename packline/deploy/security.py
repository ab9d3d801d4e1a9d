"""Who may command the plant: users, passwords, certificates and the permission rules.

* Anonymous sessions may browse, read and subscribe; only an authenticated user may
  call a method or write (:class:`CommandRuleset`): an anonymous call is refused
  with BadUserAccessDenied before it reaches the machine.
* A user is a name and a password, checked against a users file of salted scrypt
  hashes (:func:`add_user`); no password is stored, and none is ever taken from a
  command line (:func:`read_password`: a file or an environment variable).
* Username tokens are taken only over the Basic256Sha256 SignAndEncrypt endpoint
  (the plant offers that one and an unsecured one for anonymous reading): a user
  token on an unsecured channel, an unknown user or a wrong password fails at
  session activation with BadUserAccessDenied (:class:`PasswordUserManager`).
* A user is an ``operator`` (may take control and command) or an ``observer``
  (read and subscribe only): the users file marks an observer with ``:observer``
  after its record, and :class:`CommandRuleset` refuses its calls and writes.
* With a trust list, a client certificate that is not in it (nor issued by one in
  it) is refused at session creation (:class:`TrustList`), counted, and logged in
  one line.
* Every refusal is counted (:class:`Refusals`) and published by the plant.

Certificates are self-signed application certificates (:func:`make_certificates`,
asyncua's helpers over ``cryptography``).
"""

from __future__ import annotations

import collections
import contextvars
import dataclasses
import hashlib
import hmac
import ipaddress
import logging
import os
import secrets
import socket
from pathlib import Path

from asyncua import ua
from asyncua.crypto.permission_rules import USER_TYPES, PermissionRuleset, User, UserRole
from asyncua.server.user_managers import UserManager

PASSWORD_ENV = "PACKLINE_OPCUA_PASSWORD"
ROLES = ("operator", "observer")  # may command; may only read and subscribe
_log = logging.getLogger("packline.deploy.plant")
_SCRYPT = dict(n=2**14, r=8, p=1)
_MUTATING = (
    ua.ObjectIds.CallRequest_Encoding_DefaultBinary,
    ua.ObjectIds.WriteRequest_Encoding_DefaultBinary,
)


def hash_password(password: str, salt: bytes | None = None) -> str:
    """A salted scrypt record of ``password``: ``scrypt$N$r$p$SALT$HASH`` (hex)."""
    salt = salt if salt is not None else secrets.token_bytes(16)
    digest = hashlib.scrypt(password.encode(), salt=salt, **_SCRYPT)
    return "$".join(["scrypt", *(str(_SCRYPT[k]) for k in "nrp"), salt.hex(), digest.hex()])


def verify_password(password: str, record: str) -> bool:
    """Whether ``password`` matches a :func:`hash_password` record (constant time)."""
    try:
        kind, n, r, p, salt, digest = record.split("$")
        if kind != "scrypt":
            return False
        got = hashlib.scrypt(
            password.encode(), salt=bytes.fromhex(salt), n=int(n), r=int(r), p=int(p)
        )
    except ValueError:
        return False
    return hmac.compare_digest(got.hex(), digest)


def read_users(path: str | os.PathLike) -> dict[str, str]:
    """The users file: one ``name:record[:role]`` a line, ``#`` comments and blanks skipped.

    Returns:
        name -> record (the scrypt record, with ``:observer`` after it for an
        observer; :func:`split_record` parts them).

    Raises:
        ValueError: a malformed line (its number), an unknown role, a duplicate
            name, or an unreadable file.
    """
    users: dict[str, str] = {}
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as err:
        raise ValueError(f"users file {path}: {err.strerror}") from None
    for number, line in enumerate(lines, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, record = line.partition(":")
        if not sep or not name or not record.startswith("scrypt$"):
            raise ValueError(f"users file {path}, line {number}: expected NAME:scrypt$...")
        role = record.partition(":")[2]
        if role and role not in ROLES:
            raise ValueError(f"users file {path}, line {number}: role {role!r}, not {ROLES}")
        if name in users:
            raise ValueError(f"users file {path}, line {number}: user {name!r} twice")
        users[name] = record
    return users


def split_record(record: str) -> tuple[str, str]:
    """A users-file record as (scrypt record, role); the role is ``operator`` unless marked."""
    hashed, _, role = record.partition(":")
    return hashed, role or "operator"


def add_user(path: str | os.PathLike, name: str, password: str, role: str = "operator") -> None:
    """Add ``name`` to the users file (made with mode 0600 if missing), or replace it.

    Args:
        path: the users file.
        name: the user name (no colon, no surrounding blanks).
        password: its password (only a salted hash is stored).
        role: ``operator`` (may command) or ``observer`` (read and subscribe only).
    """
    if not name or ":" in name or name != name.strip():
        raise ValueError(f"user name {name!r}: no colon, no surrounding blanks")
    if not password:
        raise ValueError("empty password")
    if role not in ROLES:
        raise ValueError(f"role {role!r}: one of {ROLES}")
    path = Path(path)
    users = read_users(path) if path.exists() else {}
    users[name] = hash_password(password) + ("" if role == "operator" else f":{role}")
    text = "".join(f"{n}:{r}\n" for n, r in users.items())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def read_password(password_file: str | os.PathLike | None, env: str = PASSWORD_ENV) -> str:
    """A password from a file (its first line) or else the environment variable ``env``.

    Raises:
        ValueError: neither is given, or the file is unreadable or empty.
    """
    if password_file is not None:
        try:
            text = Path(password_file).read_text()
        except OSError as err:
            raise ValueError(f"password file {password_file}: {err.strerror}") from None
        password = text.splitlines()[0] if text else ""
        if not password:
            raise ValueError(f"password file {password_file} is empty")
        return password
    password = os.environ.get(env, "")
    if not password:
        raise ValueError(f"no password: give --password-file or set {env}")
    return password


class Refusals:
    """Counts of refused requests by reason.

    ``auth``: bad credentials at activation; ``insecure``: a user token on an
    unsecured channel; ``certificate``: a client certificate not trusted;
    ``anonymous``: an anonymous call or write; ``observer``: a call or write by an
    observer; ``control``: a command, control request or release by a session that
    may not (another holds control, or it does not).
    """

    def __init__(self) -> None:
        self.counts: collections.Counter = collections.Counter()

    def add(self, reason: str) -> None:
        self.counts[reason] += 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())


@dataclasses.dataclass(eq=False)
class Identity(User):
    """An authenticated session's user: its name, role and client application URI.

    One object per activated session (compared by identity), so two sessions of
    the same user are told apart by ``number``.
    """

    app_uri: str = ""
    observer: bool = False
    number: int = 0

    @property
    def label(self) -> str:
        """``user (application URI) #number``: how the plant names the session."""
        return f"{self.name} ({self.app_uri or 'no application URI'}) #{self.number}"


# The user of the request being processed: set by CommandRuleset.check_validity, which
# asyncua calls in the connection's task before it runs the request (a method's handler
# runs in that task, so it reads its own caller even while other sessions interleave).
CALLER: contextvars.ContextVar[User | None] = contextvars.ContextVar("caller", default=None)


def application_uri(certificate: bytes) -> str:
    """The application URI in a DER certificate's subject alternative names ("" if none)."""
    from cryptography import x509

    try:
        cert = x509.load_der_x509_certificate(certificate)
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    except (ValueError, x509.ExtensionNotFound):
        return ""
    uris = san.value.get_values_for_type(x509.UniformResourceIdentifier)
    return uris[0] if uris else ""


class PasswordUserManager(UserManager):
    """Anonymous sessions as anonymous users; users checked against a users file.

    A username token is accepted only on a channel with a client certificate, which
    on this plant means the Basic256Sha256 SignAndEncrypt endpoint (the only secured
    one it offers). Returning None makes asyncua refuse the activation with
    BadUserAccessDenied.
    """

    def __init__(self, users: dict[str, str], refusals: Refusals):
        self.users = dict(users)
        self.refusals = refusals
        self.sessions = 0

    def get_user(self, iserver, username=None, password=None, certificate=None) -> User | None:
        """The session's user, or None to refuse it."""
        if username is None and password is None:
            return User(role=UserRole.Anonymous)
        if not certificate:  # b"" on an unsecured channel
            self.refusals.add("insecure")
            return None
        record = self.users.get(username or "")
        hashed, role = split_record(record) if record is not None else ("", "")
        if record is None or password is None or not verify_password(password, hashed):
            self.refusals.add("auth")
            return None
        self.sessions += 1
        return Identity(role=UserRole.User, name=username, app_uri=application_uri(certificate),
                        observer=role == "observer", number=self.sessions)  # fmt: skip


class CommandRuleset(PermissionRuleset):
    """Anonymous users and observers read, browse and subscribe; calls and writes need
    an operator."""

    def __init__(self, refusals: Refusals):
        user_ids = {ua.NodeId(i) for i in USER_TYPES}
        self._anonymous = user_ids - {ua.NodeId(i) for i in _MUTATING}
        self._user = user_ids
        self.refusals = refusals

    def check_validity(self, user, action_type_id, body) -> bool:
        """Whether ``user`` may send a request of type ``action_type_id``."""
        CALLER.set(user)
        role = getattr(user, "role", UserRole.Anonymous)
        observer = getattr(user, "observer", False)
        operator = role in (UserRole.User, UserRole.Admin) and not observer
        allowed = self._user if operator else self._anonymous
        if action_type_id in allowed:
            return True
        anonymous = role == UserRole.Anonymous
        reason = "observer" if observer else "anonymous" if anonymous else "forbidden"
        self.refusals.add(reason)
        return False


class TrustList:
    """The plant's certificate validator: trust only the client certificates in a folder.

    A certificate is trusted when its DER bytes equal one in the folder (``*.der``,
    ``*.pem``, ``*.crt``) or when a certificate there issued it. A refused one is
    counted (``certificate``), logged in one line, and refused with
    BadCertificateUntrusted; asyncua's own trust store, which logs a traceback for
    each attempt, is not used.

    Args:
        folder: the trusted certificates.
        refusals: where a refusal is counted.
    """

    def __init__(self, folder: Path, refusals: Refusals):
        from cryptography import x509

        self.refusals = refusals
        self.trusted: list = []
        for f in sorted(Path(folder).iterdir()):
            data = f.read_bytes() if f.suffix in (".der", ".pem", ".crt") else b""
            if data.startswith(b"-----BEGIN CERTIFICATE"):
                self.trusted.append(x509.load_pem_x509_certificate(data))
            elif data:
                self.trusted.append(x509.load_der_x509_certificate(data))

    def is_trusted(self, cert) -> bool:
        """Whether ``cert`` (an ``x509.Certificate``) is in the list or issued by one in it."""
        for t in self.trusted:
            if t == cert:
                return True
            try:
                cert.verify_directly_issued_by(t)
                return True
            except Exception:  # InvalidSignature, or another key type or issuer
                continue
        return False

    async def __call__(self, cert, app_description) -> None:
        from asyncua.common.utils import ServiceError

        if self.is_trusted(cert):
            return
        self.refusals.add("certificate")
        _log.info("refused client certificate %s (%s): not in the trust list",
                  cert.subject.rfc4514_string(), app_description.ApplicationUri)  # fmt: skip
        raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)


@dataclasses.dataclass(frozen=True)
class CertificatePair:
    """An application certificate (DER) and its private key (PEM)."""

    cert: Path
    key: Path


APP_URI_PLANT = "urn:packline:plant"
APP_URI_CONTROLLER = "urn:packline:controller"


def make_certificate(folder: Path, name: str, app_uri: str, server: bool) -> CertificatePair:
    """A self-signed application certificate ``NAME.der`` and key ``NAME.pem`` in ``folder``.

    Kept when both files are there; otherwise made anew (RSA 2048, one year, the
    application URI and this host's names in its subject alternative names), the
    key file with mode 0600.
    """
    from asyncua.crypto.cert_gen import (
        dump_private_key_as_pem,
        generate_private_key,
        generate_self_signed_app_certificate,
    )
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding
    from cryptography.x509.oid import ExtendedKeyUsageOID

    folder.mkdir(parents=True, exist_ok=True)
    pair = CertificatePair(folder / f"{name}.der", folder / f"{name}.pem")
    if pair.cert.is_file() and pair.key.is_file():
        return pair
    key = generate_private_key()
    names = [
        x509.UniformResourceIdentifier(app_uri),
        x509.DNSName(socket.gethostname()),
        x509.DNSName("localhost"),
        x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
    ]
    use = [ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]
    cert = generate_self_signed_app_certificate(
        key, f"packline {name}", {}, names, extended=use, days=365
    )
    fd = os.open(pair.key, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(dump_private_key_as_pem(key))
    pair.cert.write_bytes(cert.public_bytes(encoding=Encoding.DER))
    return pair


def make_certificates(folder: str | os.PathLike) -> tuple[CertificatePair, CertificatePair]:
    """The plant's (``plant.der``/``.pem``) and a controller's (``controller.*``) pairs."""
    folder = Path(folder)
    plant = make_certificate(folder, "plant", APP_URI_PLANT, server=True)
    controller = make_certificate(folder, "controller", APP_URI_CONTROLLER, server=False)
    return plant, controller
