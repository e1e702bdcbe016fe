"""Store-and-forward journal: every sample is in SQLite (WAL) before it is uploaded.

The runner appends samples to a :class:`ChunkBuffer` (plain lists, in the control loop). A full
chunk (e.g. 100 samples = 0.5 s at 200 Hz) is handed to the :class:`JournalWriter` thread,
which commits it; only then can the uploader see it. The control loop never touches SQLite,
so a slow disk or a checkpoint cannot make it miss a deadline. What a crash can lose is the
partial chunk still in memory and the chunks queued but not yet committed (well under a
second of data); everything committed survives a killed process and is delivered after
restart, and a run that was running when the bridge died is closed with
``stop_cause = "bridge_restart"`` (:meth:`Journal.recover_interrupted`).

Tables: ``runs`` (plan, state, the finish report and its delivery state) and ``chunks``
(run, seq, JSON body, delivery state). Delivery states: ``pending``, ``sent``, ``rejected``
(the backend refused it with a 4xx; kept with the reason, never retried unchanged).
"""

from __future__ import annotations

import json
import logging
import math
import queue
import sqlite3
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

DEFAULT_CHUNK_SAMPLES = 100
DEFAULT_CHUNK_MAX_S = 0.5
"""A chunk spans at most this much run time: samples still in the buffer are what a killed
bridge loses, so 50 Hz runs (identification, rho tests) are cut as often as 200 Hz ones."""

_SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    run_id INTEGER PRIMARY KEY,
    plan TEXT NOT NULL,
    state TEXT NOT NULL,              -- running | finished
    opened_at REAL NOT NULL,
    finish TEXT,                      -- JSON finish report once finished
    finish_state TEXT,                -- pending | sent | rejected
    finish_error TEXT
);
CREATE TABLE IF NOT EXISTS chunks (
    run_id INTEGER NOT NULL REFERENCES runs(run_id),
    seq INTEGER NOT NULL,
    n_samples INTEGER NOT NULL,
    t_first REAL NOT NULL,
    t_last REAL NOT NULL,
    body TEXT NOT NULL,
    state TEXT NOT NULL DEFAULT 'pending',
    error TEXT,
    PRIMARY KEY (run_id, seq)
);
CREATE INDEX IF NOT EXISTS chunks_pending ON chunks(state, run_id, seq);
"""


@dataclass(frozen=True)
class PendingChunk:
    """A journaled chunk not yet acknowledged by the backend."""

    run_id: int
    seq: int
    body: dict[str, Any]


@dataclass(frozen=True)
class PendingFinish:
    """A finish report whose run has no pending chunk left."""

    run_id: int
    report: dict[str, Any]


class Journal:
    """The bridge's local SQLite journal (thread-safe: one connection behind a lock).

    Parameters
    ----------
    path : database file (created with its folder); WAL mode, ``synchronous=FULL`` so a
        committed chunk survives a power cut too (commits happen off the control loop).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None,
                                   timeout=30.0)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(_SCHEMA)

    def close(self) -> None:
        """Close the connection."""
        with self._lock:
            self._db.close()

    def _write(self, sql: str, args: tuple[Any, ...] = ()) -> int:
        with self._lock:
            cur = self._db.execute(sql, args)
            return cur.rowcount

    def _read(self, sql: str, args: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    # -------------------------------------------------------------- writing (writer thread)
    def open_run(self, run_id: int, plan: dict[str, Any]) -> None:
        """Record that a run starts (idempotent: a re-opened run keeps its chunks)."""
        self._write("INSERT OR IGNORE INTO runs (run_id, plan, state, opened_at) "
                    "VALUES (?, ?, 'running', ?)", (run_id, json.dumps(plan), time.time()))

    def add_chunk(self, run_id: int, seq: int, body: dict[str, Any]) -> None:
        """Commit one chunk (its body is the PUT body of the device API)."""
        t = body["t_s"]
        self._write("INSERT INTO chunks (run_id, seq, n_samples, t_first, t_last, body) "
                    "VALUES (?, ?, ?, ?, ?, ?)",
                    (run_id, seq, len(t), t[0], t[-1], json.dumps(body, separators=(",", ":"))))

    def discard_run(self, run_id: int) -> None:
        """Forget a run that never started (it has no chunk; the backend gives it back)."""
        with self._lock:
            if not self._db.execute("SELECT 1 FROM chunks WHERE run_id=?", (run_id,)).fetchone():
                self._db.execute("DELETE FROM runs WHERE run_id=? AND state='running'", (run_id,))

    def finish_run(self, run_id: int, report: dict[str, Any]) -> None:
        """Close a run with its finish report (to be delivered after its chunks)."""
        self._write("UPDATE runs SET state='finished', finish=?, finish_state='pending' "
                    "WHERE run_id=? AND state='running'", (json.dumps(report), run_id))

    def recover_interrupted(self, cause: str = "bridge_restart") -> list[int]:
        """Close every run left running by a previous process; return their ids.

        The finish report counts what was journaled; ``stop_t_s`` is the last journaled
        sample's time (0.0 if none).
        """
        closed = []
        for (run_id,) in self._read("SELECT run_id FROM runs WHERE state='running'"):
            n_chunks, n_samples, t_last = self._read(
                "SELECT COUNT(*), COALESCE(SUM(n_samples), 0), COALESCE(MAX(t_last), 0.0) "
                "FROM chunks WHERE run_id=?", (run_id,))[0]
            self.finish_run(run_id, {
                "status": "stopped", "stop_cause": cause, "stop_t_s": float(t_last),
                "n_chunks": int(n_chunks), "n_samples": int(n_samples),
                "timing": None, "rho_result": None,
            })
            closed.append(int(run_id))
        return closed

    # ------------------------------------------------------------ delivery (uploader thread)
    def next_chunk(self) -> PendingChunk | None:
        """The oldest chunk not yet delivered, if any."""
        rows = self._read("SELECT run_id, seq, body FROM chunks WHERE state='pending' "
                          "ORDER BY run_id, seq LIMIT 1")
        if not rows:
            return None
        run_id, seq, body = rows[0]
        return PendingChunk(int(run_id), int(seq), json.loads(body))

    def next_finish(self) -> PendingFinish | None:
        """A finish report ready to send: its run is finished and has no pending chunk."""
        rows = self._read(
            "SELECT run_id, finish FROM runs r WHERE finish_state='pending' AND NOT EXISTS "
            "(SELECT 1 FROM chunks c WHERE c.run_id=r.run_id AND c.state='pending') "
            "ORDER BY run_id LIMIT 1")
        if not rows:
            return None
        return PendingFinish(int(rows[0][0]), json.loads(rows[0][1]))

    def mark_chunk(self, run_id: int, seq: int, state: str, error: str | None = None) -> None:
        """Set a chunk's delivery state (``sent`` or ``rejected`` with the reason)."""
        self._write("UPDATE chunks SET state=?, error=? WHERE run_id=? AND seq=?",
                    (state, error, run_id, seq))

    def replace_finish(self, run_id: int, report: dict[str, Any]) -> None:
        """Replace a finish report not yet delivered (e.g. a cause the backend does not know)."""
        self._write("UPDATE runs SET finish=? WHERE run_id=? AND finish_state='pending'",
                    (json.dumps(report), run_id))

    def mark_finish(self, run_id: int, state: str, error: str | None = None) -> None:
        """Set a finish report's delivery state."""
        self._write("UPDATE runs SET finish_state=?, finish_error=? WHERE run_id=?",
                    (state, error, run_id))

    # ----------------------------------------------------------------------------- queries
    def pending_count(self) -> int:
        """Chunks plus finish reports not yet delivered."""
        (chunks,), = self._read("SELECT COUNT(*) FROM chunks WHERE state='pending'")
        (finishes,), = self._read("SELECT COUNT(*) FROM runs WHERE finish_state='pending'")
        return int(chunks) + int(finishes)

    def run_state(self, run_id: int) -> dict[str, Any] | None:
        """A run's journal state: state, finish report, delivery counts (None if unknown)."""
        rows = self._read("SELECT state, finish, finish_state, finish_error FROM runs "
                          "WHERE run_id=?", (run_id,))
        if not rows:
            return None
        state, finish, finish_state, finish_error = rows[0]
        counts = dict(self._read("SELECT state, COUNT(*) FROM chunks WHERE run_id=? "
                                 "GROUP BY state", (run_id,)))
        return {"state": state, "finish": json.loads(finish) if finish else None,
                "finish_state": finish_state, "finish_error": finish_error, "chunks": counts}

    def chunks_of(self, run_id: int) -> list[dict[str, Any]]:
        """Every journaled chunk body of a run, in order."""
        return [json.loads(b) for (b,) in self._read(
            "SELECT body FROM chunks WHERE run_id=? ORDER BY seq", (run_id,))]


class JournalWriter:
    """A thread that commits journal writes in order; producers never wait for SQLite.

    Parameters
    ----------
    journal : the journal.
    on_commit : called after each commit (the uploader's wake-up).
    """

    def __init__(self, journal: Journal, on_commit: Callable[[], None] | None = None) -> None:
        self.journal = journal
        self.on_commit = on_commit
        self._queue: queue.SimpleQueue[tuple[str, tuple[Any, ...]] | None] = queue.SimpleQueue()
        self._idle = threading.Event()
        self._idle.set()
        self._thread = threading.Thread(target=self._run, name="journal-writer", daemon=True)
        self._thread.start()
        self.error: BaseException | None = None

    def submit(self, op: str, *args: Any) -> None:
        """Queue ``journal.<op>(*args)`` (returns at once)."""
        self._idle.clear()
        self._queue.put((op, args))

    def flush(self, timeout_s: float | None = None) -> bool:
        """Wait until everything submitted is committed; False on timeout."""
        self._queue.put(("_mark_idle", ()))
        return self._idle.wait(timeout_s)

    def close(self) -> None:
        """Commit what is queued and stop the thread."""
        self._queue.put(None)
        self._thread.join()

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            op, args = item
            if op == "_mark_idle":
                self._idle.set()
                continue
            try:
                getattr(self.journal, op)(*args)
            except Exception as exc:  # keep going: one bad write must not stop journaling
                self.error = exc
                log.exception("journal write %s failed", op)
            if self.on_commit is not None:
                self.on_commit()


class ChunkBuffer:
    """Cuts a run's samples into numbered chunks and hands each full one to the writer.

    Parameters
    ----------
    run_id : the run.
    writer : the journal writer thread.
    chunk_samples : samples per chunk at most.
    chunk_max_s : run time a chunk spans at most (s): a sample at least this much later than
        the chunk's first one starts the next chunk.
    """

    def __init__(self, run_id: int, writer: JournalWriter,
                 chunk_samples: int = DEFAULT_CHUNK_SAMPLES,
                 chunk_max_s: float = DEFAULT_CHUNK_MAX_S) -> None:
        if chunk_samples < 1:
            raise ValueError("chunk_samples must be at least 1")
        if not (math.isfinite(chunk_max_s) and chunk_max_s > 0):
            raise ValueError(f"chunk_max_s must be a finite number > 0, got {chunk_max_s!r}")
        self.run_id = run_id
        self.writer = writer
        self.chunk_samples = chunk_samples
        self.chunk_max_s = float(chunk_max_s)
        self.n_chunks = 0
        self.n_samples = 0
        self._reset()

    def _reset(self) -> None:
        self._t: list[float] = []
        self._ref: list[float] = []
        self._angle: list[float] = []
        self._pw: list[float] = []
        self._extra: dict[str, list[float]] = {}

    def add(self, t_s: float, ref_deg: float, angle_deg: float, pw_us: float,
            extra: dict[str, float]) -> None:
        """Append one sample; a full chunk goes to the writer."""
        if self._t and t_s - self._t[0] >= self.chunk_max_s - 1e-9:
            self.flush()
        self._t.append(t_s)
        self._ref.append(ref_deg)
        self._angle.append(angle_deg)
        self._pw.append(pw_us)
        for name, value in extra.items():
            self._extra.setdefault(name, []).append(value)
        if len(self._t) >= self.chunk_samples:
            self.flush()

    def flush(self) -> None:
        """Hand the partial chunk (if any) to the writer."""
        if not self._t:
            return
        body: dict[str, Any] = {"t_s": self._t, "ref_deg": self._ref,
                                "angle_deg": self._angle, "pw_us": self._pw}
        if self._extra:
            body["extra"] = self._extra
        self.writer.submit("add_chunk", self.run_id, self.n_chunks, body)
        self.n_chunks += 1
        self.n_samples += len(self._t)
        self._reset()
