"""API tokens, stored hashed in ``<state dir>/tokens.json`` (mode 0600).

A token reads ``armm.<id>.<secret>``: the id finds its row, the secret is checked against the
row's argon2id hash (argon2-cffi; a memory-hard KDF, so a stolen file does not give the tokens
away). The KDF costs ≈ 30 ms and 19 MiB per check, too much for every request of a console
polling at 10 Hz, so a token that verified once is remembered by its SHA-256 until the file
changes (a ``token revoke`` from another process is seen at the next request: the file's
identity is checked on each one, one ``stat``).

The file is written whole, to a temporary file renamed over it, under an exclusive lock, so the
daemon and ``armm-server token`` never see half a file. A file that cannot be read is an error
naming it; nothing rewrites it.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import secrets
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import argon2

from .roles import Role

NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_TOKEN_PATTERN = re.compile(r"armm\.([0-9a-f]{12})\.([A-Za-z0-9_-]{43})")
#: OWASP's argon2id floor (m = 19 MiB, t = 2, p = 1): the tokens are 256-bit random secrets, so the
#: KDF guards a stolen file, not a guessable password.
_HASHER = argon2.PasswordHasher(time_cost=2, memory_cost=19456, parallelism=1)
LOCAL_TOKEN_NAME = "local"


class StateFileError(Exception):
    """A state file that cannot be used; the message names the file."""


@dataclass(frozen=True)
class Identity:
    """Who a request comes from: the token's name, its role, and the token's id."""

    name: str
    role: Role
    token_id: str


def _stamp(path: Path) -> tuple[int, int, int] | None:
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_mtime_ns, st.st_size


def write_private(path: Path, text: str) -> None:
    """``text`` into ``path`` with mode 0600, atomically (a temporary file renamed over it)."""
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, text.encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


class TokenStore:
    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._rows: dict[str, dict[str, Any]] = {}  # by token id
        self._stamp: tuple[int, int, int] | None = ("unread",)  # type: ignore[assignment]
        self._verified: dict[bytes, Identity] = {}
        self._refresh()

    # reading ------------------------------------------------------------------------------------

    def _read(self) -> dict[str, dict[str, Any]]:
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return {}
        except (OSError, UnicodeDecodeError) as error:
            raise StateFileError(f"token store {self.path}: cannot be read ({error})") from None
        try:
            data = json.loads(text)
            rows = {row["id"]: row for row in data["tokens"]}
            for row in rows.values():
                Role.parse(row["role"])
                if not NAME_PATTERN.fullmatch(row["name"]) or not row["hash"].startswith("$argon2"):
                    raise ValueError(f"row {row['name']!r} is malformed")
        except (ValueError, KeyError, TypeError) as error:
            raise StateFileError(f"token store {self.path}: not a token file ({error}); fix or remove it") from None
        return rows

    def _refresh(self) -> None:
        stamp = _stamp(self.path)
        if stamp != self._stamp:
            self._rows = self._read()
            self._stamp = stamp
            self._verified.clear()

    def list(self) -> list[dict[str, Any]]:
        self._refresh()
        return [{"name": r["name"], "role": r["role"], "id": r["id"], "created_s": r["created_s"],
                 "expires_s": r.get("expires_s")}
                for r in sorted(self._rows.values(), key=lambda r: r["created_s"])]

    # checking -----------------------------------------------------------------------------------

    def cached(self, token: str) -> Identity | bool | None:
        """The identity of a token already verified (no KDF), ``None`` if it cannot be valid (bad
        shape, unknown id), ``False`` if only the KDF can tell."""
        self._refresh()
        hit = self._verified.get(hashlib.sha256(token.encode()).digest())
        if hit is not None:
            return None if _expired(self._rows.get(hit.token_id, {})) else hit
        match = _TOKEN_PATTERN.fullmatch(token)
        if match is None or match.group(1) not in self._rows:
            return None
        return False

    def verify(self, token: str) -> Identity | None:
        """The identity ``token`` stands for, or None. Runs the KDF for a token not seen yet: call
        it off the event loop."""
        known = self.cached(token)
        if known is not False:
            return known or None
        match = _TOKEN_PATTERN.fullmatch(token)
        assert match is not None
        row = self._rows.get(match.group(1))
        if row is None:
            return None
        try:
            _HASHER.verify(row["hash"], match.group(2))
        except argon2.exceptions.VerificationError:
            return None
        except argon2.exceptions.InvalidHashError:
            return None
        if _expired(row):
            return None
        identity = Identity(row["name"], Role.parse(row["role"]), row["id"])
        self._verified[hashlib.sha256(token.encode()).digest()] = identity
        return identity

    # changing (the CLI, and the first start) -------------------------------------------------------

    @contextlib.contextmanager
    def _locked(self) -> Iterator[dict[str, dict[str, Any]]]:
        self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        with open(self.path.with_name(f".{self.path.name}.lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            rows = self._read()
            yield rows
            write_private(self.path, json.dumps({"version": 1, "tokens": list(rows.values())}, indent=1) + "\n")
        self._refresh()

    def create(self, name: str, role: Role, expires_s: float | None = None) -> str:
        """A new token for ``name`` (refused if the name is taken), valid until the wall-clock time
        ``expires_s`` if given; the secret is returned once."""
        if not NAME_PATTERN.fullmatch(name):
            raise ValueError(f"token name {name[:64]!r}: letters, digits, '_', '.', '-', at most 64")
        with self._locked() as rows:
            if any(r["name"] == name for r in rows.values()):
                raise ValueError(f"a token named {name!r} exists; revoke it first")
            token_id = secrets.token_hex(6)
            secret = secrets.token_urlsafe(32)
            rows[token_id] = {"name": name, "role": role.name, "id": token_id, "hash": _HASHER.hash(secret),
                              "created_s": round(time.time(), 3),
                              "expires_s": None if expires_s is None else round(float(expires_s), 3)}
        return f"armm.{token_id}.{secret}"

    def revoke(self, name: str) -> bool:
        with self._locked() as rows:
            gone = [token_id for token_id, row in rows.items() if row["name"] == name]
            for token_id in gone:
                del rows[token_id]
        return bool(gone)


def _expired(row: dict[str, Any]) -> bool:
    expires = row.get("expires_s")
    return expires is not None and time.time() >= expires


def local_token(state_dir: Path) -> tuple[str | None, bool]:
    """The first-start operator token: created (with ``<state dir>/token``, mode 0600) when the
    store holds no token at all; else the one in ``<state dir>/token`` if it is still valid.
    Returns the token (None if there is none to offer) and whether it was created now."""
    store = TokenStore(state_dir / "tokens.json")
    file = state_dir / "token"
    if not store.list():
        token = store.create(LOCAL_TOKEN_NAME, Role.operator)
        write_private(file, token + "\n")
        return token, True
    try:
        token = file.read_text().strip()
    except FileNotFoundError:
        return None, False
    return (token if store.verify(token) is not None else None), False
