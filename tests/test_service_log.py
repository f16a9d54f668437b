"""service.transition_log (durable SQLite log) and service.body_limit (413 before reading)."""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import json
import re
import sqlite3
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.body_limit import BodyLimitMiddleware
from service.feed import Handoff
from service.log_errors import BatchConflict, LogError
from service.log_schema import FORGOTTEN, SCHEMA_VERSION, Layout, layout_from_json
from service.testing import cap_log_pages, wait_until
from service.transition_log import Committed, TransitionLog
from service.validation import TransitionBatch
from trainer.system import pendulum_spec

LAYOUT = Layout.of(pendulum_spec())


def batch(n: int, batch_id: str | None = None, seed: int = 0) -> TransitionBatch:
    rng = np.random.default_rng(seed)
    return TransitionBatch(
        states=rng.normal(size=(n, 2)), locations=rng.integers(0, 2, n),
        actions=rng.integers(0, 2, n), next_states=rng.normal(size=(n, 2)),
        next_locations=rng.integers(0, 2, n), batch_id=batch_id)


@pytest.fixture
def log(tmp_path: Path):
    tl = TransitionLog(tmp_path, LAYOUT)
    tl.open()
    yield tl
    tl.close()


def test_append_assigns_contiguous_sequence_numbers(log: TransitionLog) -> None:
    a = log.append_sync(batch(5))
    b = log.append_sync(batch(3, seed=1))
    assert (a.first_seq, a.last_seq, b.first_seq, b.last_seq) == (1, 5, 6, 8)
    assert (log.count, log.last_seq) == (8, 8)
    with sqlite3.connect(log.path) as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def _as_left_by(path: Path, version: int) -> None:
    """Rewrite a closed log's quarantine table and schema version as a service of an older
    `version` left them (1: no scope; 2: a scope, no forget number)."""
    columns = ["seq", "reason", "quarantined_at", *(["scope"] if version >= 2 else [])]
    kinds = {"seq": "INTEGER PRIMARY KEY", "reason": "TEXT NOT NULL",
             "quarantined_at": "REAL NOT NULL", "scope": "TEXT"}
    with sqlite3.connect(path) as db:
        db.execute(f"CREATE TABLE old ({', '.join(f'{c} {kinds[c]}' for c in columns)})")
        db.execute(f"INSERT INTO old SELECT {', '.join(columns)} FROM quarantine")
        db.execute("DROP TABLE quarantine")
        db.execute("ALTER TABLE old RENAME TO quarantine")
        db.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(version),))


@pytest.mark.parametrize("version", [str(SCHEMA_VERSION + 1), "0", "3x"])
def test_a_log_of_a_schema_it_does_not_know_is_refused_saying_what_to_do(
        tmp_path: Path, version: str) -> None:
    # The rollback of an upgrade: a newer service migrated the log. Before, the refusal said
    # "log schema version 4 is not supported (this service writes version 3)", nothing of
    # what to do, and a version that is not a number ended the start with int()'s traceback.
    tl = TransitionLog(tmp_path, LAYOUT)
    tl.open()
    tl.append_sync(batch(3))
    tl.close()
    with sqlite3.connect(tl.path) as db:
        db.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (version,))
    fix = ("a newer service wrote it; run that version or a newer one on this data dir, or "
           "restore the data dir backed up before the upgrade" if version.isdigit() and
           int(version) > SCHEMA_VERSION else "restore the data dir from a backup")
    with pytest.raises(LogError, match=rf"log schema version '{version}' is not supported "
                                       rf"\(this service reads versions 1, 2 and 3\): .*"
                                       rf"{fix}"):
        TransitionLog(tmp_path, LAYOUT).open()
    with sqlite3.connect(tl.path) as db:  # left as it was found
        assert db.execute("SELECT value FROM meta WHERE key = 'schema_version'"
                          ).fetchone()[0] == version
        assert db.execute("SELECT count(*) FROM transitions").fetchone()[0] == 3


@pytest.mark.parametrize("version", [1, 2])
def test_a_migration_of_the_log_is_said_once(tmp_path: Path, version: int,
                                             caplog: pytest.LogCaptureFixture) -> None:
    # Before, an older log was migrated without a word, and the release before then refused
    # the data dir: a rollback found out only then that it needed the data dir's backup.
    import logging

    tl = TransitionLog(tmp_path, LAYOUT)
    tl.open()
    tl.append_sync(batch(3))
    tl.close()
    _as_left_by(tl.path, version)
    for said in (1, 0):  # migrated, then as it is
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="service.transition_log"):
            tl = TransitionLog(tmp_path, LAYOUT)
            tl.open()
            tl.close()
        assert sum(f"migrated from schema version {version} to {SCHEMA_VERSION}" in r.message
                   for r in caplog.records) == said, caplog.text
    assert tl.count == 3


def test_a_quarantine_holds_for_every_model_or_for_one_domain(tmp_path: Path) -> None:
    # Schema 1 had no scope: such a log opens as version 2, its records holding for every
    # model, as they did; new records may hold for one domain only.
    tl = TransitionLog(tmp_path, LAYOUT)
    tl.open()
    tl.append_sync(batch(6))
    tl.quarantine([1], "old, for every model", None).result(10)
    tl.close()
    _as_left_by(tl.path, 1)
    tl = TransitionLog(tmp_path, LAYOUT)
    tl.open()
    try:
        with sqlite3.connect(tl.path) as db:
            assert db.execute("SELECT value FROM meta WHERE key = 'schema_version'"
                              ).fetchone()[0] == str(SCHEMA_VERSION)
        tl.quarantine([2, 3], "outside domain A", "A").result(10)
        reader = tl.reader()
        seqs = {scope: reader.after(0, 100, scopes=(scope, "net")).seqs.tolist()
                for scope in "AB"}
        assert seqs == {"A": [4, 5, 6], "B": [2, 3, 4, 5, 6]}
        assert reader.newest(10, [0, 1], scopes=("B",))[0].seqs.tolist() == [2, 3, 4, 5, 6]
        # A record for one network holds for the learners that name it, whatever domain.
        tl.quarantine([5], "its network overflows", "net").result(10)
        assert reader.after(0, 100, scopes=("B", "net")).seqs.tolist() == [2, 3, 4, 6]
        assert reader.after(0, 100, scopes=("B", "other")).seqs.tolist() == [2, 3, 4, 5, 6]
        assert reader.newest(10, [0, 1], scopes=("B", "net"))[0].seqs.tolist() == [2, 3, 4, 6]
        tl.quarantine([5], "its network overflows", None).result(10)  # as version 1 did
        # Domain B refuses row 2 as well: its record is B's now, and it is counted once.
        tl.quarantine([2], "outside domain B", "B").result(10)
        assert reader.after(0, 100, scopes=("A",)).seqs.tolist() == [2, 4, 6]
        assert reader.quarantined() == 4
        reader.close()
    finally:
        tl.close()


def test_a_forget_holds_for_every_model_and_no_narrower_record_replaces_it(
        log: TransitionLog) -> None:
    log.append_sync(batch(8))
    log.quarantine([3], "outside domain A", "A").result(10)
    log.forget(2, 4, "sensor fault").result(10)  # row 3's record for A becomes every model's
    reader = log.reader()
    try:
        for scopes in ((), ("A",), ("B", "net")):
            assert reader.after(0, 100, scopes=scopes).seqs.tolist() == [1, 5, 6, 7, 8]
        log.quarantine([2, 6], "outside domain B", "B").result(10)  # 2 stays every model's
        assert reader.after(0, 100, scopes=("A",)).seqs.tolist() == [1, 5, 6, 7, 8]
        assert reader.newest(10, [0, 1], scopes=("A",))[0].seqs.tolist() == [1, 5, 6, 7, 8]
        assert reader.quarantined() == 4 and reader.count_between(2, 4) == 3
        with sqlite3.connect(log.path) as db:
            rows = db.execute("SELECT seq, reason, scope FROM quarantine ORDER BY seq").fetchall()
        assert rows[:3] == [(s, f"{FORGOTTEN}sensor fault", None) for s in (2, 3, 4)]
        assert rows[3] == (6, "outside domain B", "B")
    finally:
        reader.close()


def test_each_forget_numbers_its_rows_once_and_says_what_a_checkpoint_missed(
        log: TransitionLog) -> None:
    log.append_sync(batch(10))
    reader = log.reader()
    try:
        assert reader.forgets() == 0
        log.forget(2, 3, "first").result(10)
        log.forget(3, 6, "second").result(10)  # row 3 keeps the first forget's number
        log.forget(3, 3, "again").result(10)  # nothing new: no number taken
        with sqlite3.connect(log.path) as db:
            numbers = dict(db.execute("SELECT seq, forget FROM quarantine").fetchall())
        assert numbers == {2: 1, 3: 1, 4: 2, 5: 2, 6: 2} and reader.forgets() == 2
        # A checkpoint written through seq 5 after forget 1 learned from rows 4 and 5.
        assert reader.forgotten_since(1, 5) == (2, 4, 5)
        assert reader.forgotten_since(0, 5) == (4, 2, 5)
        assert reader.forgotten_since(2, 10) == (0, 0, 0)
        assert reader.forgotten_since(0, 1) == (0, 0, 0)  # written before any of them
        assert reader.count_clean(1, 10) == 5
    finally:
        reader.close()


def test_a_forget_proves_nothing_about_a_write_error(log: TransitionLog) -> None:
    # Before, a forget declared the size of its whole range as written: one that wrote
    # nothing (a repeat) cleared the error that a full disk had set, and readiness with it.
    log.append_sync(batch(400))
    log.forget(1, 400, "x" * 400).result(10)
    cap_log_pages(log, 4)
    with pytest.raises(LogError, match="could not commit"):
        log.append_sync(batch(2000, seed=1))
    log.forget(1, 400, "x" * 400).result(10)
    assert log.write_error is not None
    cap_log_pages(log, None)


def test_a_version_2_log_opens_as_version_3(tmp_path: Path) -> None:
    tl = TransitionLog(tmp_path, LAYOUT)
    tl.open()
    tl.append_sync(batch(3))
    tl.quarantine([1], "outside domain A", "A").result(10)
    tl.close()
    _as_left_by(tl.path, 2)
    tl = TransitionLog(tmp_path, LAYOUT)
    tl.open()
    try:
        reader = tl.reader()
        assert reader.after(0, 10, scopes=("A",)).seqs.tolist() == [2, 3]
        tl.forget(2, 2, "fault").result(10)
        assert reader.forgets() == 1 and reader.after(0, 10).seqs.tolist() == [1, 3]
        reader.close()
    finally:
        tl.close()


def test_rows_read_back_exactly(log: TransitionLog) -> None:
    b = batch(7)
    log.append_sync(b)
    reader = log.reader()
    rows = reader.after(0, 100)
    reader.close()
    assert rows.seqs.tolist() == list(range(1, 8))
    np.testing.assert_array_equal(rows.states, b.states)  # float64, bit for bit
    np.testing.assert_array_equal(rows.next_states, b.next_states)
    np.testing.assert_array_equal(rows.actions, b.actions)
    np.testing.assert_array_equal(rows.next_locations, b.next_locations)


def test_multi_row_inserts_keep_every_row_in_order(log: TransitionLog) -> None:
    assert log._rows_per_statement == 1000  # 8 columns x 1000 rows of bound parameters
    log._rows_per_statement = 7  # chunks of 7, 7, ..., and a short last one
    b = batch(45, seed=3)
    ack = log.append_sync(b)
    reader = log.reader()
    rows = reader.after(0, 100)
    reader.close()
    assert (ack.first_seq, ack.last_seq) == (1, 45) and rows.seqs.tolist() == list(range(1, 46))
    np.testing.assert_array_equal(rows.states, b.states)
    np.testing.assert_array_equal(rows.next_locations, b.next_locations)


def test_insert_chunks_are_few_distinct_sizes() -> None:
    from service.log_schema import chunk_sizes

    for n in range(0, 3000, 37):
        sizes = chunk_sizes(n, 1000)
        assert sum(sizes) == n and all(0 < k <= 1000 for k in sizes)
        assert all(k == 1000 or k & (k - 1) == 0 for k in sizes)  # 1000 or a power of two


def test_batch_ids(log: TransitionLog) -> None:
    first = log.append_sync(batch(4, "b-1"))
    again = log.append_sync(batch(4, "b-1"))
    assert again.duplicate and (again.first_seq, again.last_seq) == (first.first_seq,
                                                                     first.last_seq)
    with pytest.raises(BatchConflict, match="b-1"):
        log.append_sync(batch(4, "b-1", seed=2))
    assert log.count == 4


def test_concurrent_appends_group_commit(log: TransitionLog) -> None:
    acks = []
    lock = threading.Lock()

    def post(i: int) -> None:
        ack = log.append_sync(batch(10, f"t-{i}", seed=i))
        with lock:
            acks.append(ack)

    threads = [threading.Thread(target=post, args=(i,)) for i in range(20)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    seqs = sorted(s for a in acks for s in range(a.first_seq, a.last_seq + 1))
    assert seqs == list(range(1, 201))
    # the same ids again, concurrently: all duplicates, nothing stored
    threads = [threading.Thread(target=post, args=(i,)) for i in range(20)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert log.count == 200 and sum(a.duplicate for a in acks) == 20


def test_async_append(log: TransitionLog) -> None:
    async def main() -> list[int]:
        acks = await asyncio.gather(*(log.append(batch(2, seed=i)) for i in range(5)))
        return [a.first_seq for a in acks]

    assert sorted(asyncio.run(main())) == [1, 3, 5, 7, 9]


def test_reopen_keeps_everything(tmp_path: Path) -> None:
    tl = TransitionLog(tmp_path, LAYOUT)
    tl.open()
    tl.append_sync(batch(6, "keep"))
    tl.close()
    tl = TransitionLog(tmp_path, LAYOUT)
    tl.open()
    assert (tl.count, tl.last_seq) == (6, 6)
    assert tl.append_sync(batch(6, "keep")).duplicate
    assert tl.append_sync(batch(1)).first_seq == 7
    tl.close()


def test_a_waiter_that_gives_up_leaves_the_writer_running(log: TransitionLog) -> None:
    # A readiness probe's timeout, a WebSocket that closes: the waiter cancels its own
    # wait, the write goes on, and the writer that resolves it goes on too.
    import asyncio

    big = [log.submit(batch(5000)) for _ in range(3)]

    async def impatient() -> None:
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(asyncio.wrap_future(log.probe()), 1e-6)
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(asyncio.wrap_future(log.submit(batch(2, "gone"))), 1e-6)

    asyncio.run(impatient())
    assert [f.result(60).count for f in big] == [5000] * 3
    assert log.append_sync(batch(2, "gone")).duplicate  # committed though nobody waited
    assert log.append_sync(batch(1)).first_seq == 15003 and log.healthy


def test_one_process_per_data_dir(log: TransitionLog, tmp_path: Path) -> None:
    import os
    import re
    import socket

    other = TransitionLog(tmp_path, LAYOUT)
    # The holder by pid and host: another container's pid (often 1) means nothing here.
    holder = re.escape(f"pid {os.getpid()} on {socket.gethostname()}")
    with pytest.raises(LogError, match=rf"in use by another service process \({holder}\)"):
        other.open()
    # The lock is the data dir's own: deleting the file that names the holder (a "stale
    # lock", to an operator) lets no second process in.
    (tmp_path / "service.lock").unlink()
    with pytest.raises(LogError, match=r"in use by another service process \(pid unknown: "
                                       r"the service.lock that names it was deleted, or it"):
        other.open()
    assert not (tmp_path / "service.lock").exists()  # the refused leaves no empty file behind
    log.close()
    other.open()  # released with the first
    other.close()


def test_layout_is_fixed_per_data_dir(tmp_path: Path) -> None:
    tl = TransitionLog(tmp_path, LAYOUT)
    tl.open()
    tl.close()
    other = Layout("pendulum", ("theta", "omega"), ("left", "right", "none"),
                   ("Upright", "Fallen"))
    with pytest.raises(LogError, match="use another data dir"):
        TransitionLog(tmp_path, other).open()
    renamed = Layout("renamed", LAYOUT.state_names, LAYOUT.actions, LAYOUT.locations,
                     LAYOUT.outputs)
    ok = TransitionLog(tmp_path, renamed)
    ok.open()
    ok.close()
    # The same names with another G at a location would turn the logged falls into safe
    # transitions for the learner that replays them: refused, naming the outputs.
    assert LAYOUT.outputs == (1, -1)
    flipped = Layout("pendulum", LAYOUT.state_names, LAYOUT.actions, LAYOUT.locations,
                     (1, 1))
    with pytest.raises(LogError, match=r"Fallen \(G \+1\)"):
        TransitionLog(tmp_path, flipped).open()


def test_a_log_from_before_the_outputs_takes_them_once(tmp_path: Path) -> None:
    import sqlite3

    old = Layout("pendulum", LAYOUT.state_names, LAYOUT.actions, LAYOUT.locations)
    assert "outputs" not in old.to_json()
    tl = TransitionLog(tmp_path, old)
    tl.open()
    tl.close()
    tl = TransitionLog(tmp_path, LAYOUT)  # today's service on that log
    tl.open()
    tl.close()
    with sqlite3.connect(tmp_path / "transitions.sqlite3") as conn:
        stored = conn.execute("SELECT value FROM meta WHERE key = 'layout'").fetchone()[0]
    assert layout_from_json(stored) == LAYOUT
    flipped = Layout("pendulum", LAYOUT.state_names, LAYOUT.actions, LAYOUT.locations, (1, 1))
    with pytest.raises(LogError, match="use another data dir"):
        TransitionLog(tmp_path, flipped).open()


def test_newest_reads_only_what_fits(log: TransitionLog) -> None:
    b = batch(300, seed=4)
    log.append_sync(b)
    reader = log.reader()
    rows, upto = reader.newest(20, unsafe_locations=[1])
    reader.close()
    assert upto == 300 and len(rows) == 40
    assert (rows.next_locations == 1).sum() == 20
    assert rows.seqs.tolist() == sorted(rows.seqs.tolist())
    unsafe_seqs = np.flatnonzero(b.next_locations == 1)[-20:] + 1
    assert set(unsafe_seqs.tolist()) <= set(rows.seqs.tolist())


def test_listeners_get_exactly_the_committed_batches(log: TransitionLog) -> None:
    seen: list[list[Committed]] = []
    log.add_listener(seen.append)
    b1 = log.append_sync(batch(4, "id-1"))
    log.append_sync(batch(4, "id-1"))  # a retry: stored once, so handed over once
    b2 = log.append_sync(batch(3, seed=2))
    handed = [c for group in seen for c in group]
    assert [(c.first_seq, c.last_seq) for c in handed] == [(b1.first_seq, b1.last_seq),
                                                           (b2.first_seq, b2.last_seq)]
    reader = log.reader()
    rows = reader.after(0, 100)
    reader.close()
    np.testing.assert_array_equal(np.concatenate([c.batch.states for c in handed]), rows.states)


def test_handoff_continues_from_the_learner_or_stops_at_a_gap() -> None:
    def c(first: int, n: int) -> Committed:
        return Committed(first, batch(n, seed=first))

    h = Handoff(max_rows=10)
    h.put([c(1, 3), c(4, 2)])
    assert [len(b) for b in h.take(0, 100)] == [3, 2]  # seq 1..5, in order
    assert h.take(5, 100) == []
    h.put([c(6, 2), c(8, 2), c(10, 2)])
    assert [len(b) for b in h.take(5, 3)] == [2, 2]  # stops once max_rows is reached
    h.put([c(12, 4)])
    assert h.take(7, 100) == []  # seq 8..11 were taken elsewhere: 12.. do not continue from 7
    assert [len(b) for b in h.take(11, 100)] == [4]  # ...and they do from 11
    h.put([c(16, 4), c(20, 4), c(24, 4)])  # 12 rows > 10: the oldest batch is dropped
    assert h.take(15, 100) == []  # a gap: 16..19 must come from the log
    assert [len(b) for b in h.take(19, 100)] == [4, 4]
    h.put([c(28, 4)])
    assert h.take(29, 100) == []  # a batch read in part from the log is not handed twice
    assert h.take(31, 100) == []  # and once passed it is dropped


def _write_over_pages(path: Path, pages: range) -> None:
    """What a stray writer or a failing disk does: pages of the file overwritten in place
    (same inode, same size)."""
    with contextlib.closing(sqlite3.connect(path)) as db:
        size = db.execute("PRAGMA page_size").fetchone()[0]
    with open(path, "r+b") as f:
        for page in pages:
            f.seek(page * size)
            f.write(bytes(range(256)) * (size // 256))


def test_a_log_written_over_in_place_is_broken_and_refused_at_the_next_start(
        tmp_path: Path) -> None:
    # Before, only a file deleted, replaced or cut was seen: a file damaged in place kept
    # acknowledging batches into pages it could no longer read back, readiness said ready.
    tl = TransitionLog(tmp_path, LAYOUT, check_every_s=0.02)
    tl.open()
    try:
        for k in range(20):
            tl.append_sync(batch(1000, seed=k))
        with contextlib.closing(sqlite3.connect(tl.path)) as db:  # rows into the file, WAL kept
            db.execute("PRAGMA wal_checkpoint(PASSIVE)")
        pages = tl.path.stat().st_size // 4096
        assert tl.broken is None and pages > 20
        _write_over_pages(tl.path, range(pages // 3, pages // 3 + 3))
        wait_until(lambda: tl.broken is not None, timeout=30)
        assert "fails SQLite's integrity check" in tl.broken
        with pytest.raises(LogError, match="fails SQLite's integrity check"):
            tl.append_sync(batch(1, seed=99))
    finally:
        tl.close()
    again = TransitionLog(tmp_path, LAYOUT)
    with pytest.raises(LogError, match=r"damaged .*restore the data dir from a backup, or "
                                       r"move transitions.sqlite3 and its -wal aside"):
        again.open()


def test_the_integrity_check_of_a_sound_log_finds_nothing_while_it_is_written(
        tmp_path: Path) -> None:
    tl = TransitionLog(tmp_path, LAYOUT, check_every_s=0.001)
    tl.open()
    try:
        for k in range(200):
            tl.append_sync(batch(50, seed=k))
        wait_until(lambda: tl.checks >= 3)  # it did run, while and after rows were written
        assert tl.broken is None and tl.count == 10_000
    finally:
        tl.close()
    assert tl._checker is not None and not tl._checker.is_alive()  # close() stops it


def test_a_damaged_index_is_damage_too() -> None:
    # SQLite names a damaged index by an extended code (779, SQLITE_CORRUPT_INDEX): before,
    # only the primary code 11 broke the log.
    from service.log_errors import damaged

    class Damaged(sqlite3.DatabaseError):
        sqlite_errorcode = 779

    assert damaged(Damaged("database disk image is malformed"))
    assert not damaged(sqlite3.OperationalError("database is locked"))


def test_closed_log_refuses(tmp_path: Path) -> None:
    tl = TransitionLog(tmp_path, LAYOUT)
    tl.open()
    tl.close()
    with pytest.raises(LogError, match="closed"):
        tl.submit(batch(1))


def test_a_log_that_cannot_take_a_full_batch_says_so_when_asked_at_start(
        log: TransitionLog) -> None:
    # What a full disk made fail is in memory only: a log opened again on it (a restart)
    # must find out before the service says ready, or it vouches until the next batch fails.
    log.append_sync(batch(10))
    cap_log_pages(log, 4)
    log.check_writes(2000, 10)
    assert log.write_error is not None and "no space" in log.write_error
    # How large, and which settings size it: the probe's own pages fill a small device,
    # and "no space left" alone read as a disk full of something else.
    assert re.search(r"for a write of [1-9][\d,]* bytes", log.write_error), log.write_error
    assert "SAFETY_ESTIMATOR_MAX_TRANSITIONS_PER_BATCH" in log.write_error
    assert log.append_sync(batch(1, seed=2)).count == 1  # a small write fits, proves nothing
    assert log.write_error is not None
    cap_log_pages(log, None)
    wait_until(lambda: log.write_error is None, timeout=10)  # the writer's probes see room
    log.check_writes(2000, 10)
    assert log.write_error is None  # room: nothing said


def test_an_identity_record_that_cannot_be_written_holds_the_write_error(
        log: TransitionLog, monkeypatch: pytest.MonkeyPatch) -> None:
    # Before, the next commit or probe cleared the error (a write of SQLite's worked) while
    # the record still could not be written: readiness and the mask answers flapped, and a
    # reservation whose write failed was taken as made.
    real = log.identity.write
    reserved = log.identity.reserved

    def fails(log_id: str, last_seq: int, durable: bool, reserved: int | None = None) -> None:
        raise PermissionError(13, "Permission denied", str(log.directory / "log-identity.tmp"))

    monkeypatch.setattr(log.identity, "write", fails)
    ack = log.append_sync(batch(3))
    assert ack.count == 3  # acked: stored
    # What readiness says: the record, not the batches, and no absolute path (before,
    # "PermissionError: [Errno 13] Permission denied: '/the/data/dir/log-identity.tmp'").
    assert log.write_error == (
        "the log's identity record log-identity.json cannot be written (PermissionError: "
        "Permission denied (log-identity.tmp)); the rows committed before stand")
    failures = log.write_failures
    assert log.identity.reserved == reserved  # not taken as made
    with pytest.raises(LogError, match="Permission denied"):
        log.probe().result(10)  # SQLite takes the probe's row, the record still fails
    assert log.write_failures == failures  # the same error: not counted again
    log.append_sync(batch(1, seed=2))
    assert log.write_error is not None
    monkeypatch.setattr(log.identity, "write", real)
    log.probe().result(10)
    assert log.write_error is None and log.identity.reserved > reserved
    with open(log.identity.path) as f:
        assert json.load(f)["last_seq"] == log.last_seq == 4


def test_a_start_probe_that_does_not_commit_in_time_holds_the_write_error(
        log: TransitionLog, monkeypatch: pytest.MonkeyPatch) -> None:
    # A stalled disk: before, the start's probe timed out with nothing said, and the
    # service said ready and vouched for masks while no write could be made.
    stalled, go_on = threading.Event(), threading.Event()
    real_chore = log._chore

    def slow(chore: Any) -> None:
        if chore.probe and not go_on.is_set():
            stalled.set()
            go_on.wait(30)
        real_chore(chore)

    monkeypatch.setattr(log, "_chore", slow)
    log.check_writes(100, 0.2)
    assert stalled.is_set()
    assert log.write_error == "the start's write probe had not committed after 0.2 s"
    go_on.set()  # the disk answers: the probe commits (or the writer's next one does)
    wait_until(lambda: log.write_error is None, timeout=10)


def test_a_probe_larger_than_a_scratch_row_is_written_in_parts_and_removed(
        log: TransitionLog, monkeypatch: pytest.MonkeyPatch) -> None:
    # SQLite refuses a blob over its length limit: a probe in one row that large would
    # fail on any disk, and the write error it set would never clear.
    import service.transition_log as tlog

    monkeypatch.setattr(tlog, "PROBE_ROW_BYTES", 1000)
    log._needed = 2500
    log.probe().result(10)
    assert log.write_error is None
    with contextlib.closing(sqlite3.connect(log.path)) as db:
        assert db.execute("SELECT count(*) FROM meta WHERE key GLOB 'write_probe*'"
                          ).fetchone() == (0,)
    log._needed = 2500  # the probe's success cleared it
    chore = log._probe_chore(concurrent.futures.Future())
    assert [args for _, args in chore.transactions[0]] == [
        ("write_probe.0", 1000), ("write_probe.1", 1000), ("write_probe.2", 500)]
    log._needed = 0


def test_the_start_probes_no_larger_a_batch_than_one_body_carries() -> None:
    from service.settings import Settings
    from service.state import largest_batch

    spec = pendulum_spec()
    assert largest_batch(Settings(), spec) == Settings().max_transitions_per_batch
    # 100 000 rows allowed (the most), but a 4 MiB body carries fewer of even the shortest
    # records.
    capped = largest_batch(Settings(max_transitions_per_batch=100_000), spec)
    record = b'{"state":[0,0],"location":"Fallen","action":0,"next_state":[0,0],' \
             b'"next_location":"Fallen"},'
    assert capped == Settings().max_body_bytes // len(record)


def test_a_write_error_stands_until_a_write_as_large_as_the_failed_one_works(
        log: TransitionLog) -> None:
    log.append_sync(batch(10))
    cap_log_pages(log, 4)
    with pytest.raises(LogError, match="could not commit") as refused:
        log.append_sync(batch(2000, seed=1))
    assert refused.value.no_space and log.write_error is not None
    # What made readiness flap: a small write still works, yet every batch of 2000 fails.
    assert log.append_sync(batch(1, seed=2)).count == 1
    assert log.write_error is not None
    for _ in range(2):  # each readiness probe writes as much as the failed batch: refused
        with pytest.raises(LogError, match="full"):
            log.probe().result(10)
        assert log.write_error is not None
    with pytest.raises(LogError, match="could not commit"):
        log.append_sync(batch(2000, seed=1))
    cap_log_pages(log, None)  # room again: the probe's write of that size works
    log.probe().result(10)
    assert log.write_error is None
    assert log.append_sync(batch(2000, seed=1)).count == 2000
    with sqlite3.connect(log.path) as db:  # the probe's scratch row is gone
        assert db.execute("SELECT count(*) FROM meta WHERE key GLOB 'write_probe*'"
                          ).fetchone() == (0,)
    # A real batch as large as the failed one clears the error as well.
    cap_log_pages(log, 4)
    with pytest.raises(LogError, match="could not commit"):
        log.append_sync(batch(2000, seed=3))
    cap_log_pages(log, None)
    log.append_sync(batch(2000, seed=3))
    assert log.write_error is None


# --------------------------------------------------------------------------- body limit


def run_middleware(headers: list[tuple[bytes, bytes]], chunks: list[bytes], limit: int
                   ) -> tuple[list[dict], int]:
    """Drive the middleware around an app that reads the whole body; count chunks pulled."""
    pulled = 0
    sent: list[dict] = []

    async def receive() -> dict:
        nonlocal pulled
        pulled += 1
        more = pulled < len(chunks)
        return {"type": "http.request", "body": chunks[pulled - 1], "more_body": more}

    async def send(message: dict) -> None:
        sent.append(message)

    async def app(scope: dict, receive_, send_) -> None:
        from fastapi import HTTPException

        body = b""
        while True:
            try:
                message = await receive_()
            except HTTPException:
                raise
            body += message.get("body", b"")
            if not message.get("more_body"):
                break
        await send_({"type": "http.response.start", "status": 200, "headers": []})
        await send_({"type": "http.response.body", "body": b"ok"})

    mw = BodyLimitMiddleware(app, limit)
    asyncio.run(mw({"type": "http", "headers": headers}, receive, send))
    return sent, pulled


def test_body_limit_by_content_length_keeps_nothing() -> None:
    # Over DRAIN_FACTOR limits: answered before a byte is read.
    sent, pulled = run_middleware([(b"content-length", b"5000")], [b"x" * 5000], 1000)
    assert sent[0]["status"] == 413 and pulled == 0
    assert b"1000 bytes" in sent[1]["body"]
    # Within them: read to its end and dropped first, so that a client which reads its
    # answer once its body is sent gets the 413, not a reset.
    sent, pulled = run_middleware([(b"content-length", b"3000")], [b"x" * 1000] * 3, 1000)
    assert sent[0]["status"] == 413 and pulled == 3
    # Unless it asked to be told first: reading would invite the body (a 100 Continue).
    sent, pulled = run_middleware([(b"content-length", b"3000"), (b"expect", b"100-continue")],
                                  [b"x" * 1000] * 3, 1000)
    assert sent[0]["status"] == 413 and pulled == 0


async def _under_body_timeout(timeout_s: float, messages: list[dict], app=None,
                              cancel_after: float | None = None
                              ) -> tuple[list[dict], BaseException | None, int]:
    """Run `app` (default: one that reads the whole body) under the body limit; the body
    is `messages`, then nothing more ever comes; optionally the request's task is
    cancelled from outside after `cancel_after` s. (sent, escaped, timers left)."""
    loop = asyncio.get_running_loop()
    pending = list(reversed(messages))
    sent: list[dict] = []

    async def receive() -> dict:
        if pending:
            return pending.pop()
        await asyncio.Event().wait()  # the rest never comes
        raise AssertionError("unreachable")

    async def send(message: dict) -> None:
        sent.append(message)

    async def read_all(scope: dict, receive_, send_) -> None:
        while (await receive_()).get("more_body"):
            pass

    mw = BodyLimitMiddleware(app or read_all, 1000, timeout_s=timeout_s)
    task = asyncio.ensure_future(mw({"type": "http", "headers": []}, receive, send))
    if cancel_after is not None:
        loop.call_later(cancel_after, task.cancel)
    escaped: BaseException | None = None
    try:
        await task
    except BaseException as e:  # noqa: BLE001 - what escapes is the observation
        escaped = e
    # Timers still armed once the request is over (none of the test's own are left).
    live = [h for h in loop._scheduled if not h.cancelled()]  # type: ignore[attr-defined]
    return sent, escaped, len(live)


_ONE_CHUNK = [{"type": "http.request", "body": b"x", "more_body": True}]


def test_a_stalled_body_is_answered_408_naming_the_setting() -> None:
    sent, escaped, live = asyncio.run(_under_body_timeout(0.05, _ONE_CHUNK))
    assert escaped is None and sent[0]["status"] == 408
    assert b"BODY_TIMEOUT_S" in sent[1]["body"] and live == 0


def test_a_cancelled_request_stays_cancelled_and_leaves_no_timer() -> None:
    # Cancelled from outside (a shutdown) before the deadline: the cancellation goes on,
    # no 408 is made up, and the body timer is gone with the request.
    sent, escaped, live = asyncio.run(
        _under_body_timeout(30.0, _ONE_CHUNK, cancel_after=0.05))
    assert isinstance(escaped, asyncio.CancelledError) and sent == [] and live == 0


def test_every_task_waiting_for_the_body_times_out() -> None:
    # Two readers at once (a disconnect listener beside a body read): both are cancelled
    # at the deadline, not only the last one to start waiting.
    outcome: dict[str, str] = {}

    async def app(scope: dict, receive_, send_) -> None:
        async def read(name: str) -> None:
            try:
                while (await receive_()).get("more_body"):
                    pass
            except BaseException as e:
                outcome[name] = type(e).__name__
                raise

        a = asyncio.ensure_future(read("a"))
        await asyncio.sleep(0)  # a waits in receive
        b = asyncio.ensure_future(read("b"))
        _, pending = await asyncio.wait([a, b], timeout=5.0)
        outcome["still waiting"] = str(len(pending))
        for reader in pending:  # one still waiting would otherwise hang the test
            reader.cancel()
        await asyncio.gather(a, b, return_exceptions=True)

    asyncio.run(_under_body_timeout(0.05, _ONE_CHUNK, app))
    assert outcome == {"a": "BodyTimeout", "b": "BodyTimeout", "still waiting": "0"}


def test_a_body_that_arrived_in_time_is_read_even_after_the_deadline() -> None:
    # The limit is on the client's sending, not on how fast the app reads: after the
    # deadline a receive still gets what has arrived (and only a wait is refused).
    async def app(scope: dict, receive_, send_) -> None:
        first = await receive_()
        await asyncio.sleep(0.1)  # past the deadline before the next read
        second = await receive_()
        body = first["body"] + second["body"]
        await send_({"type": "http.response.start", "status": 200, "headers": []})
        await send_({"type": "http.response.body", "body": body})

    body = [{"type": "http.request", "body": b"x", "more_body": True},
            {"type": "http.request", "body": b"y", "more_body": False}]
    sent, _, _ = asyncio.run(_under_body_timeout(0.05, body, app))
    assert sent[0]["status"] == 200 and sent[1]["body"] == b"xy"


def test_a_receive_that_keeps_its_message_through_the_cancel_leaves_no_cancel_behind() -> None:
    # A receive() that already had a message may absorb the cancellation and return it
    # (anyio-style servers): the message counts, and the task is not left cancelling.
    async def run() -> tuple[int, int]:
        ready = asyncio.Event()

        async def receive() -> dict:
            with contextlib.suppress(asyncio.CancelledError):
                await ready.wait()  # cancelled: the message arrived as the deadline struck
            return {"type": "http.request", "body": b"x", "more_body": False}

        seen: list[int] = []

        async def app(scope: dict, receive_, send_) -> None:
            message = await receive_()
            seen.append(asyncio.current_task().cancelling())  # type: ignore[union-attr]
            await send_({"type": "http.response.start", "status": 200, "headers": []})
            await send_({"type": "http.response.body", "body": message["body"]})

        sent: list[dict] = []

        async def send(message: dict) -> None:
            sent.append(message)

        await BodyLimitMiddleware(app, 1000, timeout_s=0.05)(
            {"type": "http", "headers": []}, receive, send)
        return sent[0]["status"], seen[0]

    assert asyncio.run(run()) == (200, 0)


def test_body_limit_streamed_stops_at_the_limit() -> None:
    chunks = [b"x" * 400] * 10
    sent, pulled = run_middleware([], chunks, 1000)
    assert sent[0]["status"] == 413 and pulled == 3  # the third chunk crosses 1000 bytes
    sent, pulled = run_middleware([], [b"x" * 400] * 2, 1000)
    assert sent[0]["status"] == 200 and pulled == 2
