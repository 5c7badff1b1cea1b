"""The audit log: who did what, when, from where, and what came of it, in SQLite in the state
directory, each row chained to the one before by a SHA-256 hash.

Rows are commands (every API request that is not a read) with their outcome, refusals,
authentication failures, and every event of the event log (state transitions, faults, lease
changes). A row's ``hash`` is SHA-256 over the previous row's hash and the row's own content, so
changing, removing or reordering a row breaks the chain from there on; :func:`verify` (``armm-server
audit verify``) names the first row that does not match.

Writes happen in one thread of their own (sqlite's commit waits for the disk: never on the event
loop), in WAL mode with ``synchronous=FULL``. A command's row is committed before its answer goes
out (:meth:`AuditLog.record` waits for the commit), so a daemon killed with -9 has lost nothing it
acknowledged. Rows queued together are committed together (one fsync for a burst).

Retention (by age and by size) deletes the oldest rows and says so in a row of its own, which
carries the hash the kept chain starts from: a pruned log still verifies, and shows it was pruned.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import logging
import queue
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .tokens import StateFileError

log = logging.getLogger("armm.audit")

GENESIS = "0" * 64
COLUMNS = ("seq", "time_s", "kind", "actor", "role", "address", "method", "route", "body", "status", "detail")
_SCHEMA = """
CREATE TABLE IF NOT EXISTS audit (
    seq INTEGER PRIMARY KEY,
    time_s REAL NOT NULL,
    kind TEXT NOT NULL,
    actor TEXT, role TEXT, address TEXT, method TEXT, route TEXT, body TEXT,
    status INTEGER, detail TEXT,
    prev_hash TEXT NOT NULL,
    hash TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS audit_time ON audit (time_s);
CREATE INDEX IF NOT EXISTS audit_actor ON audit (actor, seq);
"""


def row_hash(prev_hash: str, row: dict[str, Any]) -> str:
    content = json.dumps([row.get(c) for c in COLUMNS], separators=(",", ":"), ensure_ascii=False)
    return hashlib.sha256((prev_hash + content).encode()).hexdigest()


def _connect(path: Path, lock_timeout_s: float = 10.0) -> sqlite3.Connection:
    try:
        db = sqlite3.connect(path, isolation_level=None, check_same_thread=False, timeout=lock_timeout_s)
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=FULL")
        db.executescript(_SCHEMA)
        db.execute("SELECT count(*) FROM audit").fetchone()
    except sqlite3.DatabaseError as error:
        raise StateFileError(f"audit log {path}: not an audit database ({error}); move it aside to start "
                             "a new one") from None
    return db


@dataclass
class _Pending:
    row: dict[str, Any]
    done: asyncio.Future[int] | None
    loop: asyncio.AbstractEventLoop | None


class AuditLog:
    def __init__(self, path: Path, *, retention_days: float | None = None, max_bytes: int | None = None,
                 body_max_bytes: int = 16384, lock_timeout_s: float = 10.0) -> None:
        self.path = Path(path)
        self.retention_days = retention_days
        self.max_bytes = max_bytes
        self.body_max_bytes = body_max_bytes
        self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        self._db = _connect(self.path, lock_timeout_s)
        last = self._db.execute("SELECT seq, hash FROM audit ORDER BY seq DESC LIMIT 1").fetchone()
        self._seq, self._hash = (0, GENESIS) if last is None else (last[0], last[1])
        self._queue: queue.SimpleQueue[_Pending | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self.rows_written = 0
        self.failed: str | None = None  # the last write error, until a write succeeds
        self._listeners: list[Callable[[dict[str, Any]], None]] = []

    def subscribe(self, listener: Callable[[dict[str, Any]], None]) -> None:
        """``listener(row)`` with every request row as it is recorded (a recording's commands)."""
        self._listeners.append(listener)

    # writing ---------------------------------------------------------------------------------------

    def start(self) -> None:
        self._prune()
        self._thread = threading.Thread(target=self._run, name="armm:audit", daemon=True)
        self._thread.start()

    def close(self) -> None:
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(10.0)
            self._thread = None
        self._db.close()

    def _clip(self, row: dict[str, Any]) -> dict[str, Any]:
        body = row.get("body")
        if isinstance(body, str) and len(body) > self.body_max_bytes:
            row["body"] = body[: self.body_max_bytes] + f"… ({len(body)} characters, clipped)"
        return row

    async def record(self, **row: Any) -> int:
        """Append a row and wait until it is committed; its sequence number."""
        loop = asyncio.get_running_loop()
        done: asyncio.Future[int] = loop.create_future()
        row = self._clip(row)
        self._queue.put(_Pending(row, done, loop))
        for listener in self._listeners:
            try:
                listener(row)
            except Exception:
                log.exception("audit listener %r failed", listener)
        return await done

    def note(self, **row: Any) -> None:
        """Append a row without waiting (the event stream)."""
        self._queue.put(_Pending(self._clip(row), None, None))

    def _run(self) -> None:
        last_prune = time.monotonic()
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch = [first]
            stop = False
            while len(batch) < 512:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    stop = True
                    break
                batch.append(item)
            self._write(batch)
            if time.monotonic() - last_prune > 60.0:
                last_prune = time.monotonic()
                self._prune()
            if stop:
                return

    def _append(self, row: dict[str, Any]) -> None:
        self._seq += 1
        row = {c: row.get(c) for c in COLUMNS} | {"seq": self._seq}
        row["time_s"] = round(float(row["time_s"] if row["time_s"] is not None else time.time()), 6)
        digest = row_hash(self._hash, row)
        self._db.execute("INSERT INTO audit VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                         [row[c] for c in COLUMNS] + [self._hash, digest])
        self._hash = digest

    def _write(self, batch: list[_Pending]) -> None:
        seq, prev = self._seq, self._hash
        seqs: list[int] = []
        try:
            self._db.execute("BEGIN IMMEDIATE")
            for item in batch:
                self._append(item.row)
                seqs.append(self._seq)
            self._db.execute("COMMIT")
        except sqlite3.Error as error:
            with contextlib.suppress(sqlite3.Error):
                self._db.execute("ROLLBACK")
            self._seq, self._hash = seq, prev
            self.failed = f"{type(error).__name__}: {error}"
            log.error("audit log %s: write failed (%s)", self.path, self.failed)
            for item in batch:
                if item.done is not None and item.loop is not None:
                    item.loop.call_soon_threadsafe(_settle, item.done, None, OSError(self.failed))
            return
        self.failed = None
        self.rows_written += len(batch)
        for item, n in zip(batch, seqs, strict=True):
            if item.done is not None and item.loop is not None:
                item.loop.call_soon_threadsafe(_settle, item.done, n, None)

    def _prune(self) -> None:
        """Delete the oldest rows beyond the retention, and record that it did."""
        db = self._db
        cutoff = None
        if self.retention_days is not None:
            row = db.execute("SELECT max(seq) FROM audit WHERE time_s < ?",
                             (time.time() - self.retention_days * 86400.0,)).fetchone()
            cutoff = row[0]
        if self.max_bytes is not None:
            pages, size = db.execute("PRAGMA page_count").fetchone()[0], db.execute("PRAGMA page_size").fetchone()[0]
            if pages * size > self.max_bytes:
                count, low = db.execute("SELECT count(*), min(seq) FROM audit").fetchone()
                if count:
                    cutoff = max(cutoff or 0, low + max(1, count // 10) - 1)  # the oldest tenth at a time
        if not cutoff or cutoff >= self._seq:
            return
        kept = db.execute("SELECT prev_hash FROM audit WHERE seq > ? ORDER BY seq LIMIT 1", (cutoff,)).fetchone()
        try:
            db.execute("BEGIN IMMEDIATE")
            n = db.execute("DELETE FROM audit WHERE seq <= ?", (cutoff,)).rowcount
            self._append({"kind": "retention", "actor": "daemon",
                          "detail": f"pruned {n} rows up to {cutoff} by the retention policy",
                          "body": json.dumps({"through_seq": cutoff,
                                              "kept_chain_starts_after": kept[0] if kept else None})})
            db.execute("COMMIT")
        except sqlite3.Error as error:
            with contextlib.suppress(sqlite3.Error):
                db.execute("ROLLBACK")
            log.error("audit log %s: pruning failed (%s)", self.path, error)
            return
        with contextlib.suppress(sqlite3.Error):
            db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        log.info("audit log: pruned %d rows up to %d", n, cutoff)

    # reading ---------------------------------------------------------------------------------------

    def query(self, since: int = 0, limit: int = 100, actor: str | None = None) -> list[dict[str, Any]]:
        """Rows after ``since`` (oldest first), at most ``limit``, of one actor if given. Runs on a
        connection of its own (call it off the event loop)."""
        with contextlib.closing(sqlite3.connect(self.path, timeout=10.0)) as db:
            db.row_factory = sqlite3.Row
            sql = "SELECT * FROM audit WHERE seq > ?" + (" AND actor = ?" if actor is not None else "") \
                + " ORDER BY seq LIMIT ?"
            args: list[Any] = [since] + ([actor] if actor is not None else []) + [limit]
            return [dict(r) for r in db.execute(sql, args)]

    @property
    def last_seq(self) -> int:
        return self._seq


def _settle(future: asyncio.Future[int], value: int | None, error: BaseException | None) -> None:
    if future.done():
        return
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(value)  # type: ignore[arg-type]


@dataclass(frozen=True)
class Verdict:
    ok: bool
    rows: int
    first_seq: int | None
    last_seq: int | None
    broken_seq: int | None = None
    reason: str | None = None


def _rows(db: sqlite3.Connection) -> Iterator[tuple[dict[str, Any], str, str]]:
    for values in db.execute("SELECT * FROM audit ORDER BY seq"):
        row = dict(zip(COLUMNS, values[: len(COLUMNS)], strict=True))
        yield row, values[-2], values[-1]


def verify(path: Path) -> Verdict:
    """Check the chain from the first row kept; names the first row whose hash or link is wrong."""
    path = Path(path)
    if not path.is_file():
        raise StateFileError(f"audit log {path}: no such file")
    with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
        try:
            prev: str | None = None
            count, first, last = 0, None, None
            for row, prev_hash, digest in _rows(db):
                seq = row["seq"]
                if prev is not None and prev_hash != prev:
                    return Verdict(False, count, first, last, seq, "its link to the row before does not match")
                if row_hash(prev_hash, row) != digest:
                    return Verdict(False, count, first, last, seq, "its content does not match its hash")
                if last is not None and seq != last + 1 and row["kind"] != "retention":
                    return Verdict(False, count, first, last, seq, f"rows {last + 1}…{seq - 1} are missing")
                prev, count, last = digest, count + 1, seq
                first = seq if first is None else first
        except sqlite3.DatabaseError as error:
            raise StateFileError(f"audit log {path}: not an audit database ({error})") from None
    return Verdict(True, count, first, last)
