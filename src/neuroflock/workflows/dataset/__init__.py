"""Training data from CMPC closed loops: a resumable, chunked zarr store (SPEC section 4).

:func:`generate` runs CMPC on ``cfg.runs`` seeded flocks and stores, for every run,
control step k = 0..K-1 and agent, the agent's feature vector (the shared encoder
:func:`neuroflock.learning.features.encode` on the state at the start of control
step k) and CMPC's label, the bounded acceleration it applied at step k
(``Trajectory.acc[:, k]``), with the raw trajectories at control steps so that
features can be recomputed with another encoding (:meth:`Dataset.encode`).
:func:`open_dataset` reads a store back.

Store layout (zarr v3, one directory; R runs, K control steps, n agents, d dims,
P predators (0 or 1), M obstacles, F features; float32 unless said)::

    DATA/zarr.json      group attributes: the metadata (see ``Dataset.meta``)
    DATA/features       (R, K, n, F)   encoder output at the start of step k
    DATA/labels         (R, K, n, d)   CMPC's bounded acceleration at step k
    DATA/pos, vel       (R, K+1, n, d) agents at control steps 0..K (K: final state)
    DATA/pred_pos       (R, K+1, P, d) predator at control steps
    DATA/pred_vel       (R, K+1, P, d)
    DATA/obstacles      (R, M, 6)      rows [kind, cx, cy, p1, p2, theta]
    DATA/target         (R, d)         zeros when the scenario has no target
    DATA/done           (C,) uint8     1 once chunk c is completely written
    DATA/integrity      (C, A, 40) uint8  chunk c's record: per array a of ARRAYS, the
                        size (uint64, little-endian) and blake2b-256 digest of its
                        stored chunk file (size 2**64-1: no file was stored)

Every array is chunked by run: one zarr chunk holds ``chunk_runs`` runs (the last
may hold fewer), and a chunk of runs is also the unit of work: its flocks are
simulated as one batch of the fixed shape ``chunk_runs`` inside one jitted program
(a short last chunk is padded with copies of its last flock, which are dropped), by
the calling process, by ``workers`` local processes, or by Ray tasks, each writing
its own chunks. Float arrays are filled with NaN until written.

Resumable: all arrays are created up front with their final shapes (in a temporary
directory renamed into place, so a half-created store never exists under the real
name); a chunk's arrays are written first and its ``done`` element last, every
file written atomically by zarr. A chunk counts as done only once its marker is
set, so a run killed at any moment and started again recomputes exactly the
unfinished chunks, and, because a chunk's computation depends only on the config
and its index, ends with the same bytes an uninterrupted run writes. A store made
with another config (or encoding or chunk size) refuses to be extended.

Integrity: a chunk is committed by writing its arrays, then its integrity record
(the size and checksum of every chunk file it stored, read back from disk), then its
``done`` element. Every read through :class:`Dataset` checks the files of the done
chunks it touches against their record before zarr decodes them (once per chunk and
array per opened Dataset), so a deleted, truncated, emptied or altered chunk file is
a :class:`FileFormatError` naming the store, array and runs, never NaN, garbage or a
crash in the decompressor. ``generate`` checks every done chunk when it starts and
regenerates exactly the damaged ones, which (being deterministic) then hold the same
bytes as before. Stores written before the records existed (no ``integrity`` in the
metadata) are read with a warning: only missing or truncated files (sizes against
the blosc header) can be found there, not altered bytes.

One writer at a time: ``generate`` holds :func:`neuroflock.core.locks.folder_lock`
on its output folder (a second one gets a ConfigError naming the holder). Temporary
files are zarr's ``*.partial`` files inside the store and ``.NAME.creating-*``
folders beside it; a killed run's leftovers are removed when the next run starts.

Modules: :mod:`.layout` (arrays, shapes, metadata), :mod:`.integrity` (chunk records
and their checks), :mod:`.store` (creating, opening and committing chunks),
:mod:`.generation` (:func:`~.generation.generate`) and :mod:`.reader`
(:func:`~.reader.open_dataset`).
"""
