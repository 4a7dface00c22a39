"""The behaviour-performance map of MMPRL (paper Sec. II-B-1 and Algorithm 1).

:class:`GridArchive` is an N-dimensional grid of elites, each an actor AND critic
snapshot with its performance, raw descriptor and provenance; storage grows with the
elites (in memory or memory-mapped), and a save writes the map's files into one
directory atomically. Building networks from an elite's snapshot is
:func:`mmprl_rl.networks.actor_from_params`'s job. See docs/archive.md.
"""

from mmprl_rl.archive.grid import (
    PROVENANCE_FIELDS,
    AddResult,
    AddStatus,
    Elite,
    EmptyArchiveError,
    GridArchive,
    Sample,
    SingleAddResult,
)
from mmprl_rl.archive.io import FORMAT_VERSION, ArchiveFormatError
from mmprl_rl.archive.stats import ArchiveStats, best_first, qd_score_pyribs, qd_score_qdax
from mmprl_rl.archive.storage import SnapshotLayout

__all__ = [
    "AddResult",
    "AddStatus",
    "ArchiveFormatError",
    "ArchiveStats",
    "Elite",
    "EmptyArchiveError",
    "FORMAT_VERSION",
    "GridArchive",
    "PROVENANCE_FIELDS",
    "Sample",
    "SingleAddResult",
    "SnapshotLayout",
    "best_first",
    "qd_score_pyribs",
    "qd_score_qdax",
]
