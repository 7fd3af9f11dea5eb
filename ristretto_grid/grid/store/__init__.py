"""The results database: one Zarr (format 3) store per sweep, written only by the client.

Layout (store format 2)
-----------------------
Dimensions ``run`` (one per run identity), ``fiber`` (7), ``wavelength`` (the science
wavelengths [m]) and the other dimensions of the record (``time``, ``mode``, ``psf_y``,
``psf_x``; see :mod:`ristretto_grid.record`).

* ``run`` (index coordinate): the run identity, :func:`ristretto_grid.config.run_id`.
* coordinates along ``run``: the swept parameters (``condition``, ``seeing_arcsec``,
  ``wind_mps``, ``airmass``, ``rate_hz``, ``delay_frames``, ``gain``, ``seed``, ``xao``,
  ``fidelity``, ``atmosphere``, ``duration_s``, ``model`` and one per extra axis), written
  when the run is planned, each with CF ``units`` and ``long_name``.  Their names are listed
  in the attribute ``run_coords`` and, with every other coordinate, in the group attribute
  ``coordinates`` (so that plain ``xarray.open_dataset(STORE, engine="zarr")`` makes them
  coordinates).
* ``status`` (string): ``""`` until the run is stored, then ``ok``, ``diverged`` or
  ``failed``.  It is written *after* every other variable of the run, so a run whose
  ``status`` is empty is not done, whatever else its chunks hold, and is recomputed (and
  every one of its variables rewritten) by the next sweep on the store.
* ``checksum`` (uint64): a digest of everything the store wrote for the run (its record,
  bookkeeping and status; see :mod:`.checksum`), written just before ``status``.
  :meth:`Store.verify` recomputes it: a run whose data were deleted or overwritten is
  *damaged*, reported by ``ristretto-grid status --verify`` and recomputed by the next sweep.
* per-run bookkeeping: ``label`` (the axis overrides of the point), ``config_yaml`` (the
  resolved config, YAML), ``instrument_id``, ``reason`` (why not ok; the error message),
  ``traceback``, ``host``, ``worker``, ``start_time``/``end_time`` (ISO 8601 UTC strings),
  ``run_wall_s`` (wall time of the task, process start and calibration included),
  ``attempts``, ``code_version``, ``record_attrs`` (JSON).
* the record's variables (``rho_star(run, fiber, wavelength)``, ``wfe_nm_t(run, time)``,
  ...), created when the first record that has them arrives.  NaN where a run has none.
  A record's coordinate along ``time``/``mode``/``psf_*`` is stored per run as
  ``run_time(run, time)`` etc. and as the 1-D coordinate ``time`` (when every stored run
  agrees; else ``time`` is the sample index and its ``long_name`` says so).
  :func:`open_store` turns ``run_time`` into the 1-D coordinate when all done runs agree
  (else keeps the 2-D one).  A record longer along such a dimension than the store grows it
  (shorter ones are NaN-padded).

Strings are fixed-width UTF-8 bytes (Zarr ``null_terminated_bytes``, attribute
``_Encoding: utf-8``), which xarray decodes to ``object`` arrays of ``str``: plain xarray
filters (``ds.where(ds.status == "ok", drop=True)``) and groups (``groupby("condition")``)
them.  A value longer than its array's width widens the array (doubling; the array is
rewritten beside the store and swapped in with two renames that :meth:`Store.repair`
completes or undoes).  Floats have fill value NaN; integers 0.

Files: sharding, and why a crash loses no stored run
----------------------------------------------------
Every array along ``run`` is chunked ``run_chunk`` runs (default 100) along ``run`` (a record
variable whose chunk would exceed 4 MiB, such as the focal-plane images, the largest divisor
of ``run_chunk`` that fits: :func:`.layout.run_chunk_for`) and whole along its other dimensions
(except ``telemetry_time``, chunked by 1024 samples, one shard file per chunk of it:
:data:`.layout.TIME_CHUNKED_DIMS`), and the chunks are grouped into Zarr v3 *shards* of
``run_shard`` runs (the number of planned runs rounded up to a chunk, at most 10,000): a
store has one file per variable up to 10,000 runs (+1 per 10,000 runs more), whatever the
number of runs.  Chunks are zstd-compressed and end with a CRC-32C (``crc32c`` codec; the
shard index has its own), so a flipped byte is an error on read, never a wrong number.

Zarr rewrites a whole shard when one of its chunks changes.  Each shard (like every other
file of the store) is written to a temporary file and renamed over the old one (Zarr's
``LocalStore``: ``tmp.replace(path)``, atomic on POSIX), so a reader or a writer killed at
any moment sees either the old shard or the new one, never a torn one: a crash while
rewriting a shard cannot damage the other runs it holds.  The client writes finished runs
in *batches* (:meth:`Store.write_runs`: one shard rewrite per variable per batch instead
of per run, which is what keeps the client's time per run low at 10,000 runs), in this
order: every data and bookkeeping array, then ``checksum``, then ``status``.  Killed
between two of these, the runs of the batch have an empty ``status`` (not done, recomputed
by the next sweep); the runs stored before are in the old shards and untouched.  Runs that
finished but were not yet written (at most one batch: 64 runs, or those of the last second)
are recomputed.  Resume stays run by run: the status of each run decides.

Damage: what a resume rewrites, what readers show
------------------------------------------------
A chunk that fails its CRC-32C, a truncated shard (its index fails its own CRC) or a
deleted one is found by :meth:`Store.verify` (``unreadable``: the array and its runs;
``damaged``: the done runs to recompute).  Zarr reads a chunk before writing part of it,
so a write into an unreadable chunk instead rewrites every shard it touches from what is
still readable (:meth:`~.arrays._ArrayIO._rewrite_shards`: built in a copy of the array
beside the store, each shard renamed over the old one); the unreadable chunk's runs
become fill values there, and the damaged ones among them were already marked not done.
A run in an unreadable chunk of ``status`` has the status its checksum proves (the
checksum covers the status: one of ok/diverged/failed matches), else it is not done;
a writer's open writes that chunk again.  The arrays planned with the runs (run
coordinates, ``label``, ``config_yaml``, ``instrument_id``; not under the checksum) are
written again from the plan by a resume (:meth:`Store.restore_planned`).  Unreadable run
identities (``run``) make the store unusable: :class:`StoreUnreadable`, one line.
:func:`open_readable` is the store as a Dataset past damage (``status``, ``show``,
``plot``): the runs of unreadable chunks are not done there.

Store attributes: ``grid`` (the definition of the sweep that created it), ``grids`` (every
definition added with ``--extend``), ``cube_dims``, ``run_coords``, ``coord_paths``,
``code_version``, ``code_dirty``, ``package_versions``, ``threadpools`` (BLAS/LAPACK/OpenMP
builds and thread counts of the creating client, see :mod:`.provenance`), ``created``,
``host``, ``run_chunk``, ``run_shard`` and ``history`` (one entry per sweep command run on
the store, with its client's and workers' thread pools).

Stores of format 1 (variable-length strings, one chunk per run and variable, no checksum;
e.g. ``results/baselines/nightly.zarr``) are read by :func:`open_store` too, and a sweep
resumes them in their own layout; :func:`migrate` rewrites one as format 2.

Only the client process of a sweep writes (and it holds ``<store>.lock``); any number of
readers may open the store meanwhile.

Modules: :mod:`.layout` (names, dtypes, chunking, codecs), :mod:`.arrays` (creating, growing,
widening, reading and writing arrays), :mod:`.planning` (creating a store, ``--extend``),
:mod:`.writer` (writing runs), :mod:`.dimcoords` (coordinates of the record dimensions),
:mod:`.checksum`, :mod:`.reader` (:func:`open_store`, :func:`cube`, statuses),
:mod:`.migrate` and :mod:`.core` (:class:`Store`: open, repair, history).
"""
from __future__ import annotations

from .arrays import _finish_swaps
from .checksum import Verification, _digest, _finish
from .core import Store, note_attempt, stored_attempts
from .layout import (CHECKSUM, DONE_STATUSES, META, META_WIDTH, PENDING, RUN, RUN_CHUNK, RUN_COORD_ATTRS,
                     RUN_SHARD_MAX, SHARED_DIMS, SKELETON, STORE_FORMAT, STR_MIN_WIDTH, ZSTD_LEVEL,
                     StoreUnreadable, _quiet, _str_list, config_yaml, consolidate, coord_attrs, load_config_yaml)
from .migrate import migrate
from .reader import cube, open_readable, open_store

__all__ = [
    "Store", "Verification", "StoreUnreadable", "open_store", "open_readable", "cube", "migrate", "note_attempt", "stored_attempts",
    "config_yaml", "load_config_yaml", "consolidate", "coord_attrs",
    "STORE_FORMAT", "RUN", "PENDING", "DONE_STATUSES", "SHARED_DIMS", "RUN_CHUNK", "RUN_SHARD_MAX",
    "CHECKSUM", "STR_MIN_WIDTH", "ZSTD_LEVEL", "META", "SKELETON", "META_WIDTH", "RUN_COORD_ATTRS",
]
