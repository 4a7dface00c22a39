"""The behaviour-performance map of MMPRL (paper Sec. II-B-1 and Algorithm 1).

:class:`GridArchive` is an N-dimensional grid of elites, each an actor AND critic
snapshot with its performance, raw descriptor and provenance; storage grows with the
elites (in memory or memory-mapped), saves are versioned and crash-safe. See
docs/archive.md.
"""

from mmprl_rl.archive.grid import (
    AddResult,
    AddStatus,
    Elite,
    EmptyArchiveError,
    GridArchive,
    Sample,
    SingleAddResult,
)
from mmprl_rl.archive.io import FORMAT_VERSION, ArchiveFormatError
from mmprl_rl.archive.stats import ArchiveStats, qd_score_pyribs, qd_score_qdax
from mmprl_rl.archive.storage import SnapshotLayout, network_template

__all__ = [
    "AddResult",
    "AddStatus",
    "ArchiveFormatError",
    "ArchiveStats",
    "Elite",
    "EmptyArchiveError",
    "FORMAT_VERSION",
    "GridArchive",
    "Sample",
    "SingleAddResult",
    "SnapshotLayout",
    "network_template",
    "qd_score_pyribs",
    "qd_score_qdax",
]
