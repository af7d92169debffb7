"""API keys with roles, stored hashed, and the policy that says which requests need which role.

A key is ``ssg_`` followed by 32 random bytes (base64url); only its SHA-256 is stored (a key has 256 bits of
entropy, so a slow password hash adds nothing). The key file is JSON, written atomically with mode 0600.

Policy: ``/health``, ``/ready`` and the API's description (``/docs``, ``/redoc``, ``/openapi.json``: no map data)
are open; reads (``GET``, queries, Cypher) need the ``read`` role unless
reads are open (by default: when the API is bound to loopback); ingest needs ``write``; ``/admin/*`` needs
``admin``. Roles are ordered: ``admin`` > ``write`` > ``read``.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import ipaddress
import json
import os
import secrets
import time
from dataclasses import asdict, dataclass
from enum import StrEnum
from pathlib import Path

from service.config import Settings
from service.errors import InvalidInput, NotFound

KEY_PREFIX = "ssg_"
KEYS_FORMAT_VERSION = 1


class Role(StrEnum):
    """What a key may do."""

    read = "read"
    write = "write"
    admin = "admin"

    @property
    def rank(self) -> int:
        return {"read": 0, "write": 1, "admin": 2}[self.value]

    def allows(self, needed: Role) -> bool:
        return self.rank >= needed.rank


@dataclass(frozen=True)
class ApiKey:
    """One stored key (never the key itself)."""

    key_id: str
    """Short public id (first 12 hex digits of the hash), used to list and revoke."""
    name: str
    role: Role
    sha256: str
    created_at: float
    revoked_at: float | None = None


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


def keys_file(settings: Settings) -> Path:
    """Where the keys live: ``api.api_keys_file`` or ``$SSG_HOME/api_keys.json``."""
    return settings.api.api_keys_file or (settings.home / "api_keys.json")


class KeyStore:
    """The key file: add, list, revoke, verify."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def load(self) -> list[ApiKey]:
        """All keys, revoked ones included; an absent file is an empty list.

        Raises:
            InvalidInput: the file exists but is not a key file of a known version.
        """
        if not self.path.exists():
            return []
        try:
            data = json.loads(self.path.read_text())
            if data.get("version") != KEYS_FORMAT_VERSION:
                raise InvalidInput(
                    f"{self.path}: key file version {data.get('version')!r}; expected {KEYS_FORMAT_VERSION}"
                )
            return [
                ApiKey(
                    key_id=k["key_id"],
                    name=k.get("name", ""),
                    role=Role(k["role"]),
                    sha256=k["sha256"],
                    created_at=float(k["created_at"]),
                    revoked_at=k.get("revoked_at"),
                )
                for k in data["keys"]
            ]
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise InvalidInput(f"{self.path} is not a valid API key file: {exc}") from exc

    def _save(self, keys: list[ApiKey]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "version": KEYS_FORMAT_VERSION,
            "keys": [{**asdict(k), "role": k.role.value} for k in keys],
        }
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as fh:
            json.dump(payload, fh, indent=2)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.path)

    def add(self, role: Role, name: str = "") -> tuple[str, ApiKey]:
        """Create a key; returns the key (shown once, never stored) and its stored record."""
        key = KEY_PREFIX + secrets.token_urlsafe(32)
        digest = hash_key(key)
        record = ApiKey(key_id=digest[:12], name=name, role=role, sha256=digest, created_at=time.time())
        self._save([*self.load(), record])
        return key, record

    def revoke(self, key_id: str) -> ApiKey:
        """Mark a key revoked (kept in the file for the record).

        Raises:
            NotFound: no key has this id.
        """
        keys = self.load()
        for i, k in enumerate(keys):
            if k.key_id == key_id:
                keys[i] = ApiKey(**{**asdict(k), "revoked_at": k.revoked_at or time.time()})
                self._save(keys)
                return keys[i]
        raise NotFound(f"no API key with id {key_id!r}; expected one of the ids `ssg keys list` prints")

    def active(self) -> list[ApiKey]:
        return [k for k in self.load() if k.revoked_at is None]


class KeyVerifier:
    """Checks presented keys against the active keys, reloading the file when it changes."""

    def __init__(self, store: KeyStore) -> None:
        self.store = store
        self._mtime: float | None = None
        self._keys: list[ApiKey] = []

    def _refresh(self) -> None:
        mtime = None
        with contextlib.suppress(FileNotFoundError):
            mtime = self.store.path.stat().st_mtime_ns
        if mtime != self._mtime:
            self._keys = self.store.active() if mtime is not None else []
            self._mtime = mtime

    def has_keys(self) -> bool:
        self._refresh()
        return bool(self._keys)

    def role_of(self, key: str) -> Role | None:
        """The role of an active key, or ``None``."""
        self._refresh()
        digest = hash_key(key)
        found = None
        for k in self._keys:
            if hmac.compare_digest(k.sha256, digest):
                found = k.role
        return found


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and ``localhost``."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def reads_open(settings: Settings) -> bool:
    """Whether reads need no key: ``api.open_reads`` when set, else true exactly when bound to loopback."""
    if settings.api.open_reads is not None:
        return settings.api.open_reads
    return is_loopback(settings.api.host)


def check_startup(settings: Settings, verifier: KeyVerifier) -> None:
    """Refuse to start in production without API keys.

    Raises:
        InvalidInput: ``SSG_ENV=production`` and the key file holds no active key.
    """
    if settings.env == "production" and not verifier.has_keys():
        raise InvalidInput(
            f"SSG_ENV=production needs at least one API key in {verifier.store.path}; create one with "
            "`ssg keys add --role admin`"
        )
