"""Reading the two stores of a comparison and matching their runs: by identity (``run_id``)
or by grid point (``label``), missing / new runs, renamed identities, seed ensembles."""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Set, Tuple

import numpy as np
import xarray as xr

from .. import record as rrec
from ..config import ConfigError, flatten, physics_dict
from .results import Comparison, RunRef
from .tables import seedless_identity, statuses, str_values
from ..grid.store import load_config_yaml, open_store

MATCHES = ("run_id", "label")


@dataclass
class _Side:
    path: str
    ds: xr.Dataset
    ids: List[str]
    labels: List[str]
    status: np.ndarray
    reason: List[str]
    seeds: List[str]
    _configs: Optional[List[Dict[str, Any]]] = None
    _values: Dict[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def open(cls, path: Any) -> "_Side":
        ds = open_store(path)
        n = ds.sizes["run"]
        ids = str_values(ds["run"].values)
        labels = str_values(ds["label"].values) if "label" in ds else [""] * n
        reason = str_values(ds["reason"].values) if "reason" in ds else [""] * n
        seeds = str_values(ds["seed"].values) if "seed" in ds.coords else [""] * n
        return cls(str(path), ds, ids, labels, statuses(ds), reason, seeds)

    def ref(self, i: int) -> RunRef:
        return RunRef(self.ids[i], self.labels[i], str(self.status[i]) or "not done", self.reason[i])

    def configs(self) -> List[Dict[str, Any]]:
        if self._configs is None:
            self._configs = [load_config_yaml(s) for s in str_values(self.ds["config_yaml"].values)]
        return self._configs

    def values(self, name: str) -> np.ndarray:
        if name not in self._values:
            self._values[name] = np.asarray(self.ds[name].values, dtype=float)
        return self._values[name]

    def key(self, i: int, match: str) -> str:
        if match == "run_id":
            return self.ids[i]
        lab = self.labels[i]
        if "seed=" not in lab:
            lab = f"{lab} seed={self.seeds[i]}"
        return lab

    def ensemble_key(self, i: int, match: str) -> str:
        if match == "run_id":
            return seedless_identity(self.configs()[i])
        toks = [t for t in self.labels[i].split() if not t.startswith("seed=")]
        return " ".join(toks)

    def facts(self) -> Dict[str, Any]:
        a = self.ds.attrs
        st = [str(s) for s in self.status]
        return {"path": self.path, "code_version": a.get("code_version"), "code_dirty": a.get("code_dirty"),
                "created": a.get("created"), "host": a.get("host"),
                "grid": ", ".join(str((g or {}).get("name")) for g in (a.get("grids") or [a.get("grid")])),
                "runs": len(st), "ok": st.count("ok"), "diverged": st.count("diverged"),
                "failed": st.count("failed"), "not_done": sum(1 for s in st if s not in rrec.STATUSES),
                "baseline": a.get("baseline")}


def match_runs(cmp: Comparison, N: _Side, B: _Side, match: str) -> None:
    """Fill ``cmp.matched`` (done in both), ``missing``, ``added`` and ``renamed``."""
    def index(side: _Side) -> Dict[str, int]:
        out: Dict[str, int] = {}
        for i in range(len(side.ids)):
            k = side.key(i, match)
            if k in out:
                raise ConfigError(f"{side.path}: two runs share the {match} {k!r}; compare with --match run_id")
            out[k] = i
        return out

    kn, kb = index(N), index(B)
    done_n = {k for k, i in kn.items() if N.status[i] in rrec.STATUSES}
    for k, j in kb.items():
        if B.status[j] not in rrec.STATUSES:
            cmp.notes.append(f"baseline run {B.ids[j]} ({B.labels[j]}) is not done: ignored")
            continue
        if k not in kn or k not in done_n:
            ref = B.ref(j)
            if k in kn:
                ref.reason = "not done in the new store"
            cmp.missing.append(ref)
            continue
        cmp.matched.append((N.ids[kn[k]], B.ids[j]))
    for k, i in kn.items():
        if k in kb:
            continue
        if N.status[i] in rrec.STATUSES:
            cmp.added.append(N.ref(i))
        else:
            cmp.notes.append(f"new run {N.ids[i]} ({N.labels[i]}) is not done")
    if match == "run_id" and cmp.missing and cmp.added:
        _pair_renamed(cmp, N, B)


@dataclass
class Ensembles:
    """Groups of the matched ok runs that differ only by their seed."""
    new: Dict[str, List[int]]          # ensemble key -> indices in the new store
    base: Dict[str, List[int]]         # ensemble key -> indices in the baseline
    keys: Set[str]                     # the ensembles compared (>= min_seeds ok on both sides)
    members: Set[str]                  # run ids (new store) of their members


def seed_ensembles(cmp: Comparison, N: _Side, B: _Side, match: str, min_seeds: int) -> Ensembles:
    pos_n = {r: i for i, r in enumerate(N.ids)}
    pos_b = {r: i for i, r in enumerate(B.ids)}
    ens_n: Dict[str, List[int]] = defaultdict(list)
    ens_b: Dict[str, List[int]] = defaultdict(list)
    for rn, rb in cmp.matched:
        i, j = pos_n[rn], pos_b[rb]
        if N.status[i] == rrec.STATUS_OK:
            ens_n[N.ensemble_key(i, match)].append(i)
        if B.status[j] == rrec.STATUS_OK:
            ens_b[B.ensemble_key(j, match)].append(j)
    keys = {k for k in ens_n if k in ens_b and len(ens_n[k]) >= min_seeds and len(ens_b[k]) >= min_seeds}
    members = {N.ids[i] for k in keys for i in ens_n[k]}
    return Ensembles(ens_n, ens_b, keys, members)


def _ensemble_label(label: str) -> str:
    return " ".join(t for t in label.split() if not t.startswith("seed=")) or label



def _pair_renamed(cmp: Comparison, N: _Side, B: _Side) -> None:
    """Missing and new runs at the same grid point: the config changed under the same label."""
    by_label_new = {}
    for r in cmp.added:
        by_label_new.setdefault(N.key(N.ids.index(r.run_id), "label"), r)
    for r in cmp.missing:
        j = B.ids.index(r.run_id)
        lab = B.key(j, "label")
        if lab not in by_label_new:
            continue
        rn = by_label_new[lab]
        i = N.ids.index(rn.run_id)
        a, b = flatten(physics_dict(B.configs()[j])), flatten(physics_dict(N.configs()[i]))
        diffs = [f"{k}: {a.get(k, '(none)')!r} -> {b.get(k, '(none)')!r}"
                 for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        cmp.renamed.append((rn, r, diffs))
    if cmp.renamed:
        cmp.notes.append(f"{len(cmp.renamed)} runs changed identity (same grid point, different resolved "
                         "config): compare with --match label to compare their numbers, or bless the new store")
