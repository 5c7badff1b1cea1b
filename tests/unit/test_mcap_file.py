"""The recording's writer: rotation by size, and what a crash leaves on disk (read back by mcap)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from armm_server.services.mcap_file import RecordingWriter, json_topic

TOPIC = json_topic("/test", "armm.Test", {"type": "object"})


def writer(tmp_path: Path, **changes) -> RecordingWriter:
    options = {"max_file_bytes": 10**9, "chunk_s": 0.2, "chunk_bytes": 1 << 20, "compression": "zstd",
               "queue_limit": 100_000, "metadata": {"armm.test": {"k": "v"}},
               "attachments": {"config.json": ("application/json", b"{}")}} | changes
    return RecordingWriter(tmp_path, "t", **options)


def test_files_rotate_by_size_each_whole_with_its_metadata_and_attachments(tmp_path: Path) -> None:
    w = writer(tmp_path, max_file_bytes=20_000, compression="none")
    for k in range(3000):
        w.put(TOPIC, 1_000_000 * k, {"k": k, "pad": "x" * 40})
        if k % 500 == 0:
            time.sleep(0.25)  # a chunk boundary now and then: a rotation is checked there
    w.close()
    paths = sorted(tmp_path.glob("t-*.mcap"))
    assert len(paths) >= 3 and [p.name for p in paths[:2]] == ["t-0001.mcap", "t-0002.mcap"]
    seen = []
    for path in paths:
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            assert reader.get_summary() is not None  # each finished
            assert {m.name: m.metadata for m in reader.iter_metadata()} == {"armm.test": {"k": "v"}}
            assert [a.name for a in reader.iter_attachments()] == ["config.json"]
            seen += [json.loads(m.data)["k"] for _, _, m in reader.iter_messages()]
    assert seen == list(range(3000))  # nothing lost or doubled across the files
    assert w.stats.messages == 3000 and sum(f.messages for f in w.files) == 3000


CHILD = """
import sys, time
from pathlib import Path
from armm_server.services.mcap_file import RecordingWriter, json_topic
topic = json_topic("/test", "armm.Test", {"type": "object"})
w = RecordingWriter(Path(sys.argv[1]), "crash", max_file_bytes=10**9, chunk_s=0.2, chunk_bytes=1 << 22,
                    compression="zstd", queue_limit=100_000, metadata={}, attachments={})
k = 0
start = time.monotonic()
while True:
    w.put(topic, k, {"k": k})
    k += 1
    if k % 100 == 0:
        print(k, time.monotonic() - start, flush=True)
        time.sleep(0.01)
"""


def test_a_crash_loses_at_most_the_open_chunk(tmp_path: Path) -> None:
    """The writer's process killed (SIGKILL: no finish, no summary): every message handed over
    more than a chunk's time before the kill is in the file, in order."""
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path)], stdout=subprocess.PIPE, text=True,
                             cwd=Path(__file__).resolve().parents[2])
    progress = []
    while not progress or progress[-1][1] < 2.0:
        line = child.stdout.readline()
        assert line, "the writer's process ended early"
        count, at = line.split()
        progress.append((int(count), float(at)))
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    killed_at = progress[-1][1]
    safe = max(count for count, at in progress if at <= killed_at - 0.2 - 0.3)  # a chunk, and the writer's lag
    got = []
    with open(tmp_path / "crash-0001.mcap", "rb") as stream:
        try:
            for record in StreamReader(stream).records:  # chunks broken up into their records
                if type(record).__name__ == "Message":
                    got.append(json.loads(record.data)["k"])
        except Exception:
            pass
    assert got == list(range(len(got)))
    assert len(got) >= safe > 0, (len(got), safe)


def test_the_writer_runs_at_sched_idle_and_is_lifted_to_its_niceness_to_finish(tmp_path: Path) -> None:
    w = writer(tmp_path, idle=True, nice=10)
    for _ in range(50):
        if w.policy != "normal":
            break
        time.sleep(0.02)
    tid = w._thread.native_id
    assert w.policy == "idle" and os.sched_getscheduler(tid) == os.SCHED_IDLE
    for k in range(100):
        w.put(TOPIC, k, {"k": k})
    w.close()
    assert w.policy == "nice 10" and w.stats.messages == 100  # lifted before the last messages: all written
    with open(w.files[0].path, "rb") as stream:
        assert make_reader(stream).get_summary().statistics.message_count == 100
