"""The catalog: what is in a database and what each stage did to each scan (stdlib sqlite3).

DB/catalog.sqlite holds three tables:

  scans(scan_id TEXT PRIMARY KEY, path TEXT, source TEXT, meta TEXT(json), added REAL)
  results(id INTEGER PRIMARY KEY, stage TEXT, scan_id TEXT, status TEXT, key TEXT, seconds REAL,
          error TEXT, artifact TEXT, metrics TEXT(json), time REAL, host TEXT, pid INTEGER)

  claims(stage TEXT, scan_id TEXT, host TEXT, pid INTEGER, time REAL, PRIMARY KEY (stage, scan_id))

`results` is a log: every attempt adds a row, `latest()` is the newest row of one (stage, scan).
The file is in WAL mode with a busy timeout, and every write is one short IMMEDIATE transaction on a
fresh connection, so several worker processes (or machines sharing the folder on a local disk) can
record at once. `claims` holds the scans a stage is working on right now (stage.run_stage claims each
one before its work and releases it after), so that two runs on one database share the work. A
Catalog holds only its folder, so it pickles to worker processes.
"""
from __future__ import annotations

import contextlib
import json
import os
import socket
import sqlite3
import time
from pathlib import Path

from ..errors import FacefitError
from .cache import pid_alive
from .layout import CATALOG_FILE

BUSY_TIMEOUT_S = 60.0
STATUSES = ("ok", "failed", "cached", "skipped")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS scans (
    scan_id TEXT PRIMARY KEY,
    path    TEXT NOT NULL,
    source  TEXT NOT NULL,
    meta    TEXT NOT NULL DEFAULT '{}',
    added   REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS results (
    id       INTEGER PRIMARY KEY AUTOINCREMENT,
    stage    TEXT NOT NULL,
    scan_id  TEXT NOT NULL,
    status   TEXT NOT NULL,
    key      TEXT,
    seconds  REAL,
    error    TEXT,
    artifact TEXT,
    metrics  TEXT NOT NULL DEFAULT '{}',
    time     REAL NOT NULL,
    host     TEXT,
    pid      INTEGER
);
CREATE TABLE IF NOT EXISTS claims (
    stage   TEXT NOT NULL,
    scan_id TEXT NOT NULL,
    host    TEXT NOT NULL,
    pid     INTEGER NOT NULL,
    time    REAL NOT NULL,
    PRIMARY KEY (stage, scan_id)
);
CREATE INDEX IF NOT EXISTS results_stage_scan ON results (stage, scan_id, id);
CREATE INDEX IF NOT EXISTS results_stage_status ON results (stage, status);
"""


class Catalog:
    """The catalog of the database folder `db_dir` (created on first use)."""

    def __init__(self, db_dir: str | os.PathLike):
        self.db_dir = Path(db_dir).absolute()  # a later chdir must not move the catalog
        self.path = self.db_dir / CATALOG_FILE
        if self.db_dir.exists() and not self.db_dir.is_dir():
            raise FacefitError(f"{self.db_dir} is a file, not a database folder: give a folder")
        self.db_dir.mkdir(parents=True, exist_ok=True)
        with self._connect() as con:
            con.execute("PRAGMA journal_mode=WAL")
            con.executescript(_SCHEMA)

    def __repr__(self) -> str:
        return f"Catalog({str(self.db_dir)!r})"

    @contextlib.contextmanager
    def _connect(self):
        try:
            con = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None)
        except sqlite3.Error as exc:
            raise FacefitError(f"cannot open the catalog {self.path} ({exc}): check the folder's permissions") from exc
        try:
            con.execute(f"PRAGMA busy_timeout={int(BUSY_TIMEOUT_S * 1000)}")
            con.row_factory = sqlite3.Row
            yield con
        except sqlite3.DatabaseError as exc:
            if "not a database" in str(exc) or "malformed" in str(exc):
                raise FacefitError(f"{self.path} is not a facefit catalog ({exc}): move it away and rebuild") from exc
            raise
        finally:
            con.close()

    @contextlib.contextmanager
    def _write(self):
        # IMMEDIATE takes the write lock up front, so concurrent writers queue on the busy timeout
        # instead of failing on a read-to-write lock upgrade
        with self._connect() as con:
            con.execute("BEGIN IMMEDIATE")
            try:
                yield con
                con.execute("COMMIT")
            except BaseException:
                con.execute("ROLLBACK")
                raise

    # scans -----------------------------------------------------------------------------
    def _relative(self, path: str | os.PathLike) -> str:
        """`path` relative to db_dir when it lies inside it (an absolute path, or a relative one that
        the caller meant from the working directory, e.g. 'out/db/scans/..'); else as given."""
        p = Path(path)
        root = self.db_dir.resolve()
        candidate = p if p.is_absolute() else Path.cwd() / p
        try:
            return candidate.resolve().relative_to(root).as_posix()
        except ValueError:
            return p.as_posix()  # relative to db_dir already, or outside it (kept absolute)

    def add_scan(self, scan_id: str, path: str | os.PathLike, source: str = "synthetic", meta: dict | None = None) -> None:
        """Add or update one scan; `path` is stored relative to db_dir when it lies inside it."""
        if not scan_id or not isinstance(scan_id, str):
            raise FacefitError("add_scan needs a scan id: give a non-empty string")
        with self._write() as con:
            con.execute(
                "INSERT INTO scans (scan_id, path, source, meta, added) VALUES (?, ?, ?, ?, ?) "
                "ON CONFLICT(scan_id) DO UPDATE SET path=excluded.path, source=excluded.source, meta=excluded.meta",
                (scan_id, self._relative(path), source, json.dumps(meta or {}, sort_keys=True), time.time()),
            )

    def scans(self) -> list[dict]:
        """Every scan, sorted by id: [{scan_id, path (relative to db_dir), source, meta}]."""
        with self._connect() as con:
            rows = con.execute("SELECT scan_id, path, source, meta FROM scans ORDER BY scan_id").fetchall()
        return [dict(r, meta=json.loads(r["meta"])) for r in rows]

    def scan_path(self, scan_id: str) -> Path:
        """Absolute path of one scan's file."""
        with self._connect() as con:
            row = con.execute("SELECT path FROM scans WHERE scan_id = ?", (scan_id,)).fetchone()
        if row is None:
            raise FacefitError(f"scan '{scan_id}' is not in {self.path}: run make-db or add the scan first")
        return self.db_dir / row["path"]

    # results ---------------------------------------------------------------------------
    def record(self, stage: str, scan_id: str, status: str, key: str | None = None, seconds: float | None = None,
               error: str | None = None, artifact: str | os.PathLike | None = None, metrics: dict | None = None) -> None:
        """Log one attempt of `stage` on `scan_id`; status is one of 'ok', 'failed', 'cached', 'skipped'."""
        if status not in STATUSES:
            raise FacefitError(f"unknown status '{status}': use one of {', '.join(STATUSES)}")
        with self._write() as con:
            con.execute(
                "INSERT INTO results (stage, scan_id, status, key, seconds, error, artifact, metrics, time, host, pid) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (stage, scan_id, status, key, None if seconds is None else float(seconds), error,
                 None if artifact is None else self._relative(artifact),
                 json.dumps(metrics or {}, sort_keys=True, default=_plain), time.time(), socket.gethostname(), os.getpid()),
            )

    def results(self, stage: str | None = None, status: str | None = None, latest_only: bool = False) -> list[dict]:
        """Logged attempts in order, filtered by stage and/or status.

        latest_only: only the newest attempt of each (stage, scan), filtered afterwards by status.
        """
        where, args = [], []
        if stage is not None:
            where.append("r.stage = ?")
            args.append(stage)
        sql = "SELECT r.* FROM results r"
        if latest_only:
            sql += " JOIN (SELECT MAX(id) AS id FROM results GROUP BY stage, scan_id) m ON m.id = r.id"
        if status is not None:
            where.append("r.status = ?")
            args.append(status)
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY r.id"
        with self._connect() as con:
            rows = con.execute(sql, args).fetchall()
        return [_row(r) for r in rows]

    def latest(self, stage: str, scan_id: str) -> dict | None:
        """The newest attempt of `stage` on `scan_id`, or None."""
        with self._connect() as con:
            row = con.execute(
                "SELECT * FROM results WHERE stage = ? AND scan_id = ? ORDER BY id DESC LIMIT 1", (stage, scan_id)
            ).fetchone()
        return None if row is None else _row(row)

    def counts(self, stage: str) -> dict[str, int]:
        """{status: number of scans} over the newest attempt of each scan for `stage`."""
        out: dict[str, int] = {}
        for r in self.results(stage, latest_only=True):
            out[r["status"]] = out.get(r["status"], 0) + 1
        return out

    # claims ----------------------------------------------------------------------------
    def claim(self, stage: str, scan_id: str, stale_s: float) -> dict | None:
        """Claim `scan_id` for this process's work on `stage`. Returns None when the claim is ours
        (it was free, ours already, or its holder is gone: a dead process on this machine, or a claim
        from another machine older than stale_s seconds), else the live holder's {host, pid, time}."""
        host, pid, now = socket.gethostname(), os.getpid(), time.time()
        with self._write() as con:
            row = con.execute("SELECT host, pid, time FROM claims WHERE stage = ? AND scan_id = ?",
                              (stage, scan_id)).fetchone()
            if row is not None and not (row["host"] == host and row["pid"] == pid):
                alive = pid_alive(row["pid"]) if row["host"] == host else now - row["time"] < stale_s
                if alive:
                    return dict(row)
            con.execute("INSERT OR REPLACE INTO claims (stage, scan_id, host, pid, time) VALUES (?, ?, ?, ?, ?)",
                        (stage, scan_id, host, pid, now))
        return None

    def release(self, stage: str, scan_id: str, any_owner: bool = False) -> None:
        """Drop this process's claim on `scan_id` (any_owner: whoever holds it)."""
        sql, args = "DELETE FROM claims WHERE stage = ? AND scan_id = ?", [stage, scan_id]
        if not any_owner:
            sql += " AND host = ? AND pid = ?"
            args += [socket.gethostname(), os.getpid()]
        with self._write() as con:
            con.execute(sql, args)

    def claims(self, stage: str | None = None) -> list[dict]:
        """The claims held now: [{stage, scan_id, host, pid, time}]."""
        sql, args = "SELECT * FROM claims", []
        if stage is not None:
            sql, args = sql + " WHERE stage = ?", [stage]
        with self._connect() as con:
            return [dict(r) for r in con.execute(sql + " ORDER BY stage, scan_id", args)]

    def stages(self) -> list[str]:
        """Names of the stages that have recorded anything."""
        with self._connect() as con:
            return [r[0] for r in con.execute("SELECT DISTINCT stage FROM results ORDER BY stage")]


def stage_summary(catalog: Catalog) -> dict:
    """{"scans": n, "stages": {stage: {"counts", "seconds": {mean, median, max, n} over 'ok' rows,
    "failures": {scan_id: error}}}} from the catalog."""
    import statistics

    out = {"scans": len(catalog.scans()), "stages": {}}
    for stage in catalog.stages():
        rows = catalog.results(stage, latest_only=True)
        ok_secs = [r["seconds"] for r in catalog.results(stage, "ok") if r["seconds"] is not None]
        entry: dict = {"counts": catalog.counts(stage)}
        if ok_secs:
            entry["seconds"] = {"mean": statistics.fmean(ok_secs), "median": statistics.median(ok_secs),
                                "max": max(ok_secs), "n": len(ok_secs)}
        failures = {r["scan_id"]: r["error"] for r in rows if r["status"] == "failed"}
        if failures:
            entry["failures"] = failures
        out["stages"][stage] = entry
    return out


def _plain(obj):
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return str(obj)


def _row(r: sqlite3.Row) -> dict:
    d = dict(r)
    d["metrics"] = json.loads(d["metrics"] or "{}")
    return d
