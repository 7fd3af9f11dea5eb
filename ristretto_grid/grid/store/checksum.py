"""Per-run checksums: a digest of everything the store wrote for a run, and its verification.

``checksum(run)`` (uint64) is written just before ``status``; :meth:`Store.verify`
recomputes it from the stored values, so a run whose data were deleted or overwritten is
reported *damaged* (``ristretto-grid status --verify``) and recomputed by the next sweep.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, List, Tuple

import numpy as np

from .layout import _CHECKSUM_ATTRS, CHECKSUM, DONE_STATUSES, RUN, SKELETON, _str_list

_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser, element-wise on uint64 (wraps modulo 2**64)."""
    x = x ^ (x >> np.uint64(30))
    x = x * _M1
    x = x ^ (x >> np.uint64(27))
    x = x * _M2
    return x ^ (x >> np.uint64(31))


def _salt(name: str) -> np.uint64:
    return np.uint64(zlib.crc32(name.encode()) * 0x9E3779B97F4A7C15 % 2 ** 64)


def _digest(name: str, rows: Any) -> np.ndarray:
    """Per-run digest (uint64, one per row) of one variable's rows.

    The sum over the run's elements that are not the fill value (NaN, 0, "") of a mixed
    hash of the element's bits: growing a dimension (NaN padding) or creating a variable
    after the run was written (fill) leaves it unchanged; deleting a chunk (fill) or
    changing a value changes it.  Order-independent within a run (a permutation of one
    run's values would go unnoticed; a damaged file does not do that).
    """
    salt = _salt(name)
    with np.errstate(over="ignore"):
        if isinstance(rows, list) or np.asarray(rows).dtype.kind in "SOUT":
            arr = np.asarray(rows, dtype=object)
            n = arr.shape[0] if arr.ndim else 1
            vals = _str_list(arr)
            h = np.array([zlib.crc32(v.encode("utf-8")) + 1 if v else 0 for v in vals],
                         dtype=np.uint64).reshape(n, -1)
            return np.where(h != 0, _mix(h + salt), np.uint64(0)).sum(axis=1, dtype=np.uint64)
        a = np.ascontiguousarray(rows)
        n = a.shape[0]
        a = a.reshape(n, -1)
        if a.dtype.kind == "f":
            keep = ~np.isnan(a)
            bits = a.view(np.uint64 if a.dtype.itemsize == 8 else np.uint32).astype(np.uint64)
        elif a.dtype.kind == "b":
            keep = a
            bits = a.astype(np.uint64)
        else:
            keep = a != 0
            bits = a.astype(np.int64).view(np.uint64)
        return np.where(keep, _mix(bits + salt), np.uint64(0)).sum(axis=1, dtype=np.uint64)


def _sum_digests(columns: Iterable[Tuple[str, Any]], n: int) -> np.ndarray:
    """Sum (modulo 2**64) of the digests of ``(name, rows)`` columns of ``n`` runs."""
    total = np.zeros(n, dtype=np.uint64)
    with np.errstate(over="ignore"):
        for name, rows in columns:
            total += _digest(name, rows)
    return total


def _finish(total: np.ndarray) -> np.ndarray:
    """The stored checksum of a sum of digests (never 0, which means "no checksum")."""
    with np.errstate(over="ignore"):
        return _mix(total + np.uint64(0x632BE59BD9B4E019)) | np.uint64(1)


@dataclass
class Verification:
    """What :meth:`Store.verify` found.

    ``damaged`` maps a done run's index to why it is damaged (recomputed by the next sweep);
    ``unreadable`` maps an array to the runs of its chunks that cannot be read (done or
    not); ``recovered`` maps a run whose ``status`` chunk cannot be read to the status its
    checksum proves (kept, and written again by the next sweep)."""
    checked: int = 0
    unverified: int = 0
    damaged: Dict[int, str] = field(default_factory=dict)
    unreadable: Dict[str, List[int]] = field(default_factory=dict)
    recovered: Dict[int, str] = field(default_factory=dict)

    @property
    def clean(self) -> bool:
        """No damaged run and no unreadable chunk."""
        return not self.damaged and not self.unreadable


class _Integrity:
    """Mixin of :class:`~.core.Store`: what the checksum covers, verifying and invalidating runs."""

    def _create_checksum(self, n: int) -> Any:
        """Create the (empty: 0, no checksum) checksum array of ``n`` runs."""
        return self._create(CHECKSUM, (RUN,), (n,), "int", _CHECKSUM_ATTRS, dtype=np.uint64)

    def _written_names(self) -> List[str]:
        """Arrays along run that :meth:`write_runs` writes (and the checksum covers)."""
        skip = set(SKELETON) | {RUN, CHECKSUM} | set(self._run_coords())
        return sorted(n for n, a in self.arrays().items() if self._dims(a)[:1] == (RUN,) and n not in skip)

    def _digests_but_status(self, names: List[str]) -> Tuple[np.ndarray, np.ndarray, Dict[str, np.ndarray]]:
        """(sum of the digests of every covered array but ``status``, runs with an
        unreadable chunk in one of them, name -> unreadable runs) over the store's runs."""
        arrays = self.arrays()
        n = len(self)
        total = np.zeros(n, dtype=np.uint64)
        any_bad = np.zeros(n, dtype=bool)
        bad_by: Dict[str, np.ndarray] = {}
        with np.errstate(over="ignore"):
            for name in names:
                if name == "status":
                    continue
                values, bad = self._read_rows(arrays[name])
                bad_by[name] = bad[:n]
                any_bad |= bad[:n]
                total += _digest(name, values[:n])
        return total, any_bad, bad_by

    def _recover_statuses(self, indices: Iterable[int]) -> Dict[int, str]:
        """The statuses of runs whose ``status`` chunk cannot be read, where the run's
        checksum (which covers its status) proves one: index -> status."""
        idx = [int(i) for i in indices]
        arrays = self.arrays()
        if not idx or CHECKSUM not in arrays:
            return {}
        stored, bad_ck = self._read_rows(arrays[CHECKSUM])
        stored = np.asarray(stored, dtype=np.uint64)
        total, any_bad, _ = self._digests_but_status(self._written_names())
        found: Dict[int, str] = {}
        with np.errstate(over="ignore"):
            for i in idx:
                if i >= len(total) or bad_ck[i] or any_bad[i] or stored[i] == 0:
                    continue
                for s in DONE_STATUSES:
                    if _finish(total[i:i + 1] + _digest("status", [s]))[0] == stored[i]:
                        found[i] = s
                        break
        return found

    def verify(self) -> Verification:
        """Recompute every done run's checksum; the runs that fail (or whose chunks cannot
        be read) are ``damaged``, and every unreadable chunk is listed in ``unreadable``.
        Runs of a format-1 store (no checksums) are unverified."""
        arrays = self.arrays()
        n = len(self)
        res = Verification()
        names = self._written_names()
        # unreadable chunks of every array along run; those the checksum covers are read
        # (once) below, with their digests
        later = set(names) - {"status"} if CHECKSUM in arrays else set()
        for name, arr in arrays.items():
            if self._dims(arr)[:1] == (RUN,) and name not in later:
                _, bad = self._read_rows(arr)
                if bad.any():
                    res.unreadable[name] = [int(i) for i in np.flatnonzero(bad[:n])]
        status_bad = set(res.unreadable.get("status", []))
        status = np.asarray(self.statuses(), dtype=object)
        res.recovered = {i: str(status[i]) for i in sorted(status_bad) if status[i] in DONE_STATUSES}
        done = np.isin(status, list(DONE_STATUSES))
        if CHECKSUM not in arrays:
            res.unverified = int(done.sum())
            return res
        stored, bad_ck = self._read_rows(arrays[CHECKSUM])
        stored = np.asarray(stored, dtype=np.uint64)
        why: Dict[int, str] = {}
        for i in sorted(status_bad):               # written (a checksum) but no status proven
            if i not in res.recovered and (bad_ck[i] or stored[i] != 0):
                why[i] = "unreadable chunk of status (its status cannot be proven from its checksum)"
        total, _, bad_by = self._digests_but_status(names)
        for name, bad in bad_by.items():
            if bad.any():
                res.unreadable[name] = [int(i) for i in np.flatnonzero(bad)]
        res.unreadable = dict(sorted(res.unreadable.items()))
        with np.errstate(over="ignore"):
            if "status" in names:
                total += _digest("status", status[:n])
        for name, bad in bad_by.items():
            for i in np.flatnonzero(bad & done):
                why.setdefault(int(i), f"unreadable chunk of {name} (checksum error or damaged file)")
        expect = _finish(total)
        for i in np.flatnonzero(done):
            i = int(i)
            if i in why:
                continue
            if bad_ck[i]:
                why[i] = "unreadable chunk of checksum"
            elif stored[i] == 0:
                if self.format >= 2:
                    why[i] = "no checksum stored (its chunk was lost)"
                else:
                    res.unverified += 1
            elif stored[i] != expect[i]:
                why[i] = "stored values differ from their checksum (deleted or overwritten data)"
        res.damaged = dict(sorted(why.items()))
        res.checked = int(done.sum()) - res.unverified
        return res

    def invalidate(self, indices: Iterable[int]) -> None:
        """Mark runs not done (their status emptied): the next sweep recomputes them."""
        idx = sorted(set(int(i) for i in indices))
        if idx:
            self._write_rows("status", idx, [""] * len(idx))
