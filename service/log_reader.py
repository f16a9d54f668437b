"""Reading the transition log back: by sequence number, screened by its quarantine."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.log_schema import QUARANTINED, SELECTED, connect, trainable
from trainer.transitions import COLUMNS, Transitions


@dataclass(frozen=True)
class Rows(Transitions):
    """Transitions read back from the log, oldest first, with their sequence numbers."""

    seqs: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """(n,) int64."""

    @property
    def last_seq(self) -> int:
        return int(self.seqs[-1]) if len(self) else 0



class LogReader:
    """Reads transitions back by sequence number; one per thread."""

    def __init__(self, path: Path, n_state: int) -> None:
        self.n_state = n_state
        self._conn = connect(path)

    def close(self) -> None:
        self._conn.close()

    def _decode(self, rows: list[tuple[Any, ...]]) -> Rows:
        n, s = len(rows), self.n_state
        if n == 0:
            return Rows.empty(s, seqs=np.zeros(0, dtype=np.int64))
        seq, *values = zip(*rows, strict=True)
        return Rows(
            **{c.name: np.frombuffer(b"".join(v), dtype="<f8").reshape(n, s) if c.is_state
               else np.asarray(v, dtype=np.int64) for c, v in zip(COLUMNS, values, strict=True)},
            seqs=np.asarray(seq, dtype=np.int64))

    def after(self, seq: int, limit: int, scopes: Sequence[str] = ()) -> Rows:
        """Up to `limit` transitions with sequence number > seq, oldest first, less those
        quarantined for every model or for one of `scopes` (`trainable`)."""
        rows = self._conn.execute(
            f"SELECT {SELECTED} FROM transitions WHERE seq > ? AND {trainable(scopes)} "
            "ORDER BY seq LIMIT ?", (seq, *scopes, limit)).fetchall()
        return self._decode(rows)

    def quarantined(self) -> int:
        """Rows in the quarantine table."""
        return int(self._conn.execute(QUARANTINED).fetchone()[0])

    def forgotten_since(self, forget: int, upto_seq: int) -> tuple[int, int, int]:
        """Rows with seq <= upto_seq that forgets after number `forget` took: (how many,
        the lowest seq, the highest), (0, 0, 0) for none. A checkpoint written from this log
        through `upto_seq` when `forget` forgets were recorded learned from those rows."""
        n, low, high = self._conn.execute(
            "SELECT count(*), coalesce(min(seq), 0), coalesce(max(seq), 0) FROM quarantine "
            "WHERE forget > ? AND seq <= ?", (forget, upto_seq)).fetchone()
        return int(n), int(low), int(high)

    def forgets(self) -> int:
        """The number of the last forget that took a row (0: none)."""
        return int(self._conn.execute(
            "SELECT coalesce(max(forget), 0) FROM quarantine").fetchone()[0])

    def count_clean(self, first_seq: int, last_seq: int, scopes: Sequence[str] = ()) -> int:
        """Rows with first_seq <= seq <= last_seq that a learner of `scopes` may train on
        (`trainable`): with no scopes, those no record for every model (a forget) holds."""
        row = self._conn.execute(
            f"SELECT count(*) FROM transitions WHERE seq BETWEEN ? AND ? AND {trainable(scopes)}",
            (first_seq, last_seq, *scopes))
        return int(row.fetchone()[0])

    def count_between(self, first_seq: int, last_seq: int) -> int:
        """Rows with first_seq <= sequence number <= last_seq."""
        row = self._conn.execute("SELECT count(*) FROM transitions WHERE seq BETWEEN ? AND ?",
                                 (first_seq, last_seq))
        return int(row.fetchone()[0])

    def newest(self, per_group: int, unsafe_locations: list[int], after_seq: int = 0,
               scopes: Sequence[str] = ()) -> tuple[Rows, int]:
        """The newest `per_group` transitions into unsafe and into safe locations.

        That is all a double buffer of capacity `per_group` can hold, so a
        replay after a restart reads at most 2 * capacity rows however long
        the log is; only rows with seq > `after_seq` count, less those quarantined for
        every model or for one of `scopes` (`trainable`). Returns the rows
        (oldest first) and the highest sequence number at the time of
        reading, from which tailing continues.
        """
        conn = self._conn
        conn.execute("BEGIN")
        try:
            upto = int(conn.execute(
                "SELECT coalesce(max(seq), 0) FROM transitions").fetchone()[0])
            marks = ",".join("?" * len(unsafe_locations))
            clean = trainable(scopes)
            parts: list[tuple[Any, ...]] = []
            if unsafe_locations:
                parts += conn.execute(
                    f"SELECT {SELECTED} FROM transitions WHERE seq > ? AND seq <= ? AND "
                    f"next_location IN ({marks}) AND {clean} ORDER BY seq DESC LIMIT ?",
                    (after_seq, upto, *unsafe_locations, *scopes, per_group)).fetchall()
                safe_sql = (f"SELECT {SELECTED} FROM transitions WHERE seq > ? AND seq <= ? "
                            f"AND next_location NOT IN ({marks}) AND {clean} "
                            "ORDER BY seq DESC LIMIT ?")
            else:
                safe_sql = (f"SELECT {SELECTED} FROM transitions WHERE seq > ? AND seq <= ? "
                            f"AND {clean} ORDER BY seq DESC LIMIT ?")
            parts += conn.execute(safe_sql, (after_seq, upto, *unsafe_locations, *scopes,
                                             per_group)).fetchall()
        finally:
            conn.execute("COMMIT")
        parts.sort(key=lambda r: r[0])
        return self._decode(parts), upto
