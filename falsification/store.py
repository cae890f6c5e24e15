"""One SQLite database per campaign (write-ahead log), holding every evaluation.

Rows are committed one generation part at a time, in one transaction with nothing else, so a
crash loses at most the batch in flight, and a resumed campaign re-reads every stored row
instead of simulating it again. ``meta`` holds the campaign's identity (its config without the
budget) and the versions it ran with.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS evals (
    idx INTEGER PRIMARY KEY,      -- order of evaluation over the whole campaign
    generation INTEGER NOT NULL,
    member INTEGER NOT NULL,      -- index of the point within its generation's ask
    point TEXT NOT NULL,          -- JSON list, the point in [0, 1]^D
    spawn_t_s TEXT,               -- JSON list of repaired spawn times; NULL for an invalid point
    weighted REAL,                -- objective (minimised); NULL for an invalid point
    robustness_m REAL,
    vr_robustness_m REAL,
    collided INTEGER,
    vr_collided INTEGER,
    verdict TEXT,                 -- falsification.confirm verdict
    contacts TEXT,                -- JSON list of FCL contacts
    trace_sha256 TEXT,
    batch_size INTEGER,
    batch_row INTEGER,
    divergence REAL,              -- divergence objective (maximised): max ||a_d - a*|| over the episode's states
    states TEXT,                  -- JSON list of the compared states (divergence objective only)
    UNIQUE (generation, member)
);
"""
COLUMNS = (
    "idx, generation, member, point, spawn_t_s, weighted, robustness_m, vr_robustness_m, collided, vr_collided,"
    " verdict, contacts, trace_sha256, batch_size, batch_row, divergence, states"
)
ADDED_COLUMNS = {"divergence": "REAL", "states": "TEXT"}
"""Columns added after the first campaigns: a database without them gets them, empty, on opening."""


class CampaignError(ValueError):
    """A campaign that cannot start or resume (names what differs)."""


@dataclass(frozen=True)
class EvalRow:
    idx: int
    generation: int
    member: int
    point: list[float]
    spawn_t_s: list[float] | None
    weighted: float | None
    robustness_m: float | None
    vr_robustness_m: float | None
    collided: bool
    vr_collided: bool
    verdict: str | None
    contacts: list[dict]
    trace_sha256: str | None
    batch_size: int | None
    batch_row: int | None
    divergence: float | None = None
    """The divergence objective's value (None under the robustness objective, or for an invalid point)."""
    states: list[dict] = field(default_factory=list)
    """The states the divergence objective compared (``dmps_verify.compare.sweep_row``'s fields)."""

    @property
    def valid(self) -> bool:
        return self.spawn_t_s is not None


def _num(x: float | None) -> float | None:
    """SQLite keeps inf, but JSON and NULL checks are simpler with finite floats or None."""
    return None if x is None else float(x)


class CampaignStore:
    """The campaign database at ``path`` (created when missing)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.db = sqlite3.connect(self.path)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=NORMAL")
        self.db.executescript(SCHEMA)
        have = {r[1] for r in self.db.execute("PRAGMA table_info(evals)")}
        with self.db:
            for name, kind in ADDED_COLUMNS.items():
                if name not in have:
                    self.db.execute(f"ALTER TABLE evals ADD COLUMN {name} {kind}")

    def close(self) -> None:
        self.db.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def meta(self) -> dict:
        return {k: json.loads(v) for k, v in self.db.execute("SELECT key, value FROM meta")}

    def bind(self, identity: dict, versions: dict) -> None:
        """Records the campaign's identity, or checks it against the stored one."""
        stored = self.meta().get("identity")
        if stored is None:
            with self.db:
                self.db.execute("INSERT INTO meta VALUES ('identity', ?)", (json.dumps(identity, sort_keys=True),))
                self.db.execute("INSERT INTO meta VALUES ('versions', ?)", (json.dumps(versions, sort_keys=True),))
            return
        for key in sorted(set(stored) | set(identity)):
            if stored.get(key) != identity.get(key):
                raise CampaignError(
                    f"{self.path} holds a campaign with {key} = {stored.get(key)!r}, not {identity.get(key)!r};"
                    " use another --out, or the same settings to resume it"
                )

    def rows(self) -> list[EvalRow]:
        cur = self.db.execute(f"SELECT {COLUMNS} FROM evals ORDER BY idx")
        out = []
        for r in cur:
            out.append(
                EvalRow(
                    idx=r[0],
                    generation=r[1],
                    member=r[2],
                    point=json.loads(r[3]),
                    spawn_t_s=None if r[4] is None else json.loads(r[4]),
                    weighted=r[5],
                    robustness_m=r[6],
                    vr_robustness_m=r[7],
                    collided=bool(r[8]),
                    vr_collided=bool(r[9]),
                    verdict=r[10],
                    contacts=json.loads(r[11]) if r[11] else [],
                    trace_sha256=r[12],
                    batch_size=r[13],
                    batch_row=r[14],
                    divergence=r[15],
                    states=json.loads(r[16]) if r[16] else [],
                )
            )
        return out

    def append(self, rows: list[EvalRow]) -> None:
        """Adds rows in one transaction."""
        with self.db:
            self.db.executemany(
                f"INSERT INTO evals ({COLUMNS}) VALUES ({', '.join('?' * 17)})",
                [
                    (
                        r.idx,
                        r.generation,
                        r.member,
                        json.dumps(r.point),
                        None if r.spawn_t_s is None else json.dumps(r.spawn_t_s),
                        _num(r.weighted),
                        _num(r.robustness_m),
                        _num(r.vr_robustness_m),
                        int(r.collided),
                        int(r.vr_collided),
                        r.verdict,
                        json.dumps(r.contacts),
                        r.trace_sha256,
                        r.batch_size,
                        r.batch_row,
                        _num(r.divergence),
                        json.dumps(r.states) if r.states else None,
                    )
                    for r in rows
                ],
            )
