"""The audit log's chain and retention, on its own (the daemon's use of it: test_access.py)."""

from __future__ import annotations

import asyncio
import sqlite3
import time

from armm_server.access.audit import AuditLog, verify


async def test_rows_are_chained_and_pruning_by_age_is_a_row_of_the_chain(tmp_path) -> None:
    db = tmp_path / "audit.db"
    log = AuditLog(db, retention_days=1.0)
    log.start()
    old = time.time() - 3 * 86400.0
    for i in range(5):
        await log.record(time_s=old + i, kind="command", actor="ann", route=f"/old/{i}", status=200)
    for i in range(3):
        await log.record(kind="command", actor="bob", route=f"/new/{i}", status=202)
    log.close()
    assert verify(db).ok and verify(db).rows == 8
    AuditLog(db, retention_days=1.0).close()  # a start prunes (as a running log does each minute)
    reopened = AuditLog(db, retention_days=1.0)
    reopened.start()
    reopened.close()
    with sqlite3.connect(db) as reader:
        rows = reader.execute("SELECT seq, kind, route, detail FROM audit ORDER BY seq").fetchall()
    assert [r[2] for r in rows if r[1] == "command"] == ["/new/0", "/new/1", "/new/2"]
    assert rows[-1][1] == "retention" and "pruned 5 rows up to 5" in rows[-1][3]
    verdict = verify(db)
    assert verdict.ok and verdict.first_seq == 6 and verdict.last_seq == 9


async def test_pruning_by_size_keeps_the_newest_rows_and_the_chain(tmp_path) -> None:
    db = tmp_path / "audit.db"
    log = AuditLog(db, max_bytes=20_000, body_max_bytes=4096)
    log.start()
    await asyncio.gather(*(log.record(kind="command", actor="ann", body="x" * 1000, status=200) for _ in range(100)))
    log.close()
    grown = AuditLog(db, max_bytes=20_000)
    grown.start()  # beyond the size: the oldest tenth goes
    grown.close()
    verdict = verify(db)
    assert verdict.ok and verdict.first_seq == 11 and verdict.rows == 91


async def test_a_body_longer_than_the_cap_is_clipped_and_says_so(tmp_path) -> None:
    log = AuditLog(tmp_path / "audit.db", body_max_bytes=256)
    log.start()
    seq = await log.record(kind="command", body="y" * 10_000)
    log.close()
    (row,) = [r for r in log.query(0, 10) if r["seq"] == seq]
    assert len(row["body"]) < 400 and "10000 characters, clipped" in row["body"]
