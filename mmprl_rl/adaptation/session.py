"""A resumable, crash-safe M-BOA adaptation session for a real robot (paper Sec. II-B-2).

After damage, M-BOA picks which elite of the map the robot tries next. On a real robot a
trial is a person running the suggested policy and typing in the distance it walked, so
the optimiser cannot live in one process: every command is a separate program run (often
minutes apart), and any of them may be killed. :class:`AdaptationSession` keeps the whole
state in one session directory::

    <session>/
      session.json          the map (path and fingerprint), the M-BOA options, the
                            trials [(cell, measured distance)], the pending suggestion,
                            the --plugin modules of the map's domain
      policies/<cell>/      the exported actor of each suggested elite (on next)

The M-BOA state itself is never stored: a recording ``tell`` rebuilds it by replaying
the recorded trials into a fresh :class:`~mmprl_rl.adaptation.MBOA` over the map. M-BOA is
deterministic (same map, same options, same trials -> same posterior, same next
suggestion), so ``session.json`` stays small and human-readable. What M-BOA reports
after each trial (the best so far, ``max mu_t``, the stopping rule, the posterior's best
cell, and ``next``: the elite it suggests next, with its ``mu``, ``sigma`` and
acquisition) is recorded with the trial (``posterior``; before the first, ``prior``,
written by ``start``), so ``next``, ``status`` and ``undo`` read the file alone and
import neither torch nor GPyTorch (``next`` does when it exports); the next replay checks
those numbers bit for bit. Every command writes it with
:func:`mmprl_rl.checkpoint.atomic_write_json` while holding the directory
(:func:`mmprl_rl.checkpoint.hold_run_dir`), so a command killed at any moment (``kill
-9`` included) leaves the state of before or after it, and the next command resumes
identically.

The map is read from its two record files (``meta.json`` and ``elites.npz``, the format of
:mod:`mmprl_rl.archive.io`); their SHA-256 is taken at :meth:`AdaptationSession.start`
and checked by every later command, which refuses to go on if the map changed on disk.
The snapshots are read only to export a policy. docs/real_robot.md is the user's guide::

    session = AdaptationSession.start("runs/map", "adapt/L3", preset="paper")
    suggestion = session.next()         # cell, predicted distance +- std, policy files
    session.tell(1.73)                  # what the robot walked
    session.status().stop_reason        # None while M-BOA goes on
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mmprl_rl.adaptation.config import MBOAConfig
from mmprl_rl.checkpoint import (
    RunDirBusyError,
    atomic_write_json,
    hold_run_dir,
    readable_dir,
    remove_debris,
)
from mmprl_rl.map_files import (
    MapFileError,
    map_fingerprint,
    record_files,
    verify_elite_files,
)

if TYPE_CHECKING:
    from mmprl_rl.adaptation.mboa import MBOA

__all__ = ["PLAUSIBLE_FACTOR", "POLICY_DIR", "SESSION_FILE", "AdaptationSession",
           "SessionBusyError", "SessionError", "SessionStatus", "Suggestion", "TrialRecord"]

SESSION_FILE = "session.json"
"""The session directory's one state file."""

POLICY_DIR = "policies"
"""Where :meth:`AdaptationSession.next` exports the suggested elites' actors."""

_MAGIC = "mmprl_rl.adaptation.session"
_VERSION = 1
PLAUSIBLE_FACTOR = 3.0
"""A told distance beyond this many times the map's best (at least 1 m) needs ``force``."""

_SUGGESTION_KEYS = ("trial", "cell", "predicted", "std", "acquisition", "map_performance")
"""A suggestion of M-BOA as the session file records it: each trial's, the pending one
(with :data:`_PENDING_KEYS`' two more), and the one M-BOA makes next (``next`` of
``prior`` and of each ``trials[i].posterior``; null once M-BOA has stopped)."""
_PENDING_KEYS = (*_SUGGESTION_KEYS, "policy", "suggested_at")
_SUMMARY_KEYS = ("max_mean", "best_distance", "best_trial", "stop_reason",
                 "posterior_best_cell", "posterior_best_mean", "posterior_best_std")
"""M-BOA after a trial (``trials[i].posterior``) or before the first (``prior``), as
``tell`` and ``start`` record it: what ``status`` and ``undo`` show without the GP. The
record holds ``next`` too (:data:`_SUGGESTION_KEYS`), what ``next`` hands out without the
GP; a file of before it has the other keys only."""
_STOP_REASONS = (None, "alpha", "max_trials", "exhausted")

class SessionError(ValueError):
    """A command that cannot run on this session as it is (the message says why and what
    to do): no session, no pending suggestion, a bad distance, a changed map, ..."""


class SessionBusyError(SessionError):
    """Another live process runs a command on the session; nothing was done."""


@dataclass(frozen=True)
class Suggestion:
    """The elite to try next (:meth:`AdaptationSession.next`).

    Attributes:
        trial: 1-based number of the trial it is for.
        cell: Grid cell of the elite.
        predicted: Posterior mean ``mu_{t-1}`` there: the distance M-BOA expects (m).
        std: Posterior standard deviation ``sigma_{t-1}`` there (m).
        acquisition: ``mu + kappa * sigma`` there (the maximum over the map).
        map_performance: The map's own distance for the elite (the intact robot's).
        policy: Files of the exported actor, ``{format: path}`` (empty if not exported).
    """

    trial: int
    cell: tuple[int, ...]
    predicted: float
    std: float
    acquisition: float
    map_performance: float
    policy: dict[str, Path] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (paths as strings)."""
        data = dataclasses.asdict(self)
        data["cell"] = list(self.cell)
        data["policy"] = {k: str(v) for k, v in self.policy.items()}
        return data


@dataclass(frozen=True)
class TrialRecord:
    """One completed trial: the suggestion and the distance measured.

    Attributes:
        trial: 1-based trial number.
        cell: Grid cell of the elite tried.
        distance: Measured distance (m), as told.
        predicted: Posterior mean there when it was suggested (m).
        std: Posterior standard deviation there when it was suggested (m).
        best_distance: Best measured distance after this trial.
        max_mean: ``max_x mu_t(x)`` after this trial (the stopping rule's reference).
    """

    trial: int
    cell: tuple[int, ...]
    distance: float
    predicted: float
    std: float
    best_distance: float
    max_mean: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form."""
        return {**dataclasses.asdict(self), "cell": list(self.cell)}


@dataclass(frozen=True)
class SessionStatus:
    """Where the session stands (:meth:`AdaptationSession.status`).

    Attributes:
        map_path: The map.
        num_elites: Elites of the map (M-BOA's candidates).
        config: The M-BOA options.
        trials: Every completed trial, in order.
        best: The best tested elite so far (``None`` before the first trial).
        max_mean: ``max_x mu_t(x)``: the best distance the posterior expects anywhere.
        threshold: ``alpha * max_mean``: the stopping rule fires once ``best.distance``
            reaches it (``None`` when alpha is off).
        stop_reason: ``"alpha"``, ``"max_trials"``, ``"exhausted"`` or ``None`` (go on).
        pending: The suggestion awaiting a distance, if any.
        posterior_best_cell: The cell of ``max_mean``.
        posterior_best_mean, posterior_best_std: The posterior there (m).
        episode_seconds: How long one trial runs (the domain's episode length x control
            period), ``None`` when the domain was not importable at start.
    """

    map_path: Path
    num_elites: int
    config: MBOAConfig
    trials: tuple[TrialRecord, ...]
    best: TrialRecord | None
    max_mean: float
    threshold: float | None
    stop_reason: str | None
    pending: Suggestion | None
    posterior_best_cell: tuple[int, ...]
    posterior_best_mean: float
    posterior_best_std: float
    episode_seconds: float | None

    @property
    def done(self) -> bool:
        """Whether M-BOA's stopping rule has fired."""
        return self.stop_reason is not None

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form."""
        return {"map_path": str(self.map_path), "num_elites": self.num_elites,
                "config": self.config.to_dict(),
                "trials": [t.to_dict() for t in self.trials],
                "best": None if self.best is None else self.best.to_dict(),
                "max_mean": self.max_mean, "threshold": self.threshold,
                "stop_reason": self.stop_reason, "done": self.done,
                "pending": None if self.pending is None else self.pending.to_dict(),
                "posterior_best_cell": list(self.posterior_best_cell),
                "posterior_best_mean": self.posterior_best_mean,
                "posterior_best_std": self.posterior_best_std,
                "episode_seconds": self.episode_seconds}


# -- the map ----------------------------------------------------------------------------

@contextmanager
def _map_errors(map_dir: Path) -> Iterator[None]:
    """The map's missing or unreadable files as one :class:`SessionError`."""
    try:
        yield
    except FileNotFoundError:
        raise SessionError(f"map {str(map_dir)!r} is missing (moved or deleted since the "
                           f"session started?)") from None
    except ValueError as err:  # no map's meta.json there, or an unreadable pointer
        raise SessionError(f"map {str(map_dir)!r}: {err}") from None
    except OSError as err:
        raise SessionError(f"map {str(map_dir)!r}: cannot read it: "
                           f"{err.strerror or err}") from err


def _fingerprint(map_dir: Path) -> str:
    """:func:`mmprl_rl.map_files.map_fingerprint`, its errors as one :class:`SessionError`."""
    with _map_errors(map_dir):
        return map_fingerprint(map_dir)


@dataclass(frozen=True)
class _MapColumns:
    """What M-BOA needs of the map, in the archive's slot order (as ``as_columns``)."""

    cells: np.ndarray          # (n, ndim) grid coordinates
    descriptors: np.ndarray    # (n, ndim) in [0, 1]
    performance: np.ndarray    # (n,)


def _read_performance(map_dir: Path) -> np.ndarray:
    """The map's stored distances (``elites.npz``'s ``performance``, slot order)."""
    with _map_errors(map_dir):
        files = record_files(map_dir)
        with np.load(files[-1], allow_pickle=False) as data:
            return data["performance"].astype(np.float64)


def _read_columns(map_dir: Path) -> _MapColumns:
    """The cells, normalised descriptors and performances, exactly as
    :func:`~mmprl_rl.adaptation.experiments.mboa_for_archive` gives them to M-BOA."""
    from domains.common.descriptors import DescriptorSpace

    with _map_errors(map_dir):
        files = record_files(map_dir)
    meta = json.loads(files[-2].read_text())
    space = DescriptorSpace.from_dict(meta["descriptor_space"])
    with np.load(files[-1], allow_pickle=False) as data:
        flat, performance = data["cell"], data["performance"]
    cells = np.stack(np.unravel_index(flat.astype(np.int64), space.grid_shape),
                     axis=-1).astype(np.int64)
    return _MapColumns(cells=cells, descriptors=space.normalise_index(cells),
                       performance=performance.astype(np.float64))


def _cell_name(cell: Sequence[int]) -> str:
    return "_".join(str(int(c)) for c in cell)


def _new_mboa(columns: _MapColumns, config: MBOAConfig) -> MBOA:
    """A fresh M-BOA over the map's columns (imports torch and GPyTorch)."""
    from mmprl_rl.adaptation.mboa import MBOA

    return MBOA(columns.descriptors, columns.performance,
                ids=list(map(tuple, columns.cells.tolist())), config=config)


def _suggestion_record(mboa: MBOA, columns: _MapColumns) -> dict[str, Any]:
    """M-BOA's suggestion as the session records it (:data:`_SUGGESTION_KEYS`); makes it
    (:meth:`~mmprl_rl.adaptation.MBOA.suggest`) if M-BOA holds none pending."""
    suggestion = mboa.suggest()
    return {"trial": suggestion.trial, "cell": list(suggestion.id),
            "predicted": suggestion.mean, "std": suggestion.std,
            "acquisition": suggestion.acquisition,
            "map_performance": float(columns.performance[suggestion.index])}


def _summary(mboa: MBOA, columns: _MapColumns) -> dict[str, Any]:
    """What ``status`` shows of M-BOA as it is now (:data:`_SUMMARY_KEYS`) and the elite it
    suggests next (``next``; None once it has stopped). M-BOA holds that suggestion
    pending afterwards, as a replay of the state with it recorded (:func:`_replay_key`)."""
    mean, std = mboa.posterior()
    top = int(mean.argmax())
    best = mboa.best
    return {"max_mean": mboa.max_mean,
            "best_distance": None if best is None else best.performance,
            "best_trial": None if best is None else best.trial,
            "stop_reason": mboa.stop_reason,
            "posterior_best_cell": [int(c) for c in columns.cells[top]],
            "posterior_best_mean": float(mean[top]), "posterior_best_std": float(std[top]),
            "next": None if mboa.done else _suggestion_record(mboa, columns)}


def _current_summary(state: Mapping[str, Any]) -> Mapping[str, Any] | None:
    """M-BOA's record for the session as it stands: the last trial's ``posterior``, or
    ``prior`` before the first (None in a file of before those records)."""
    trials = state["trials"]
    return trials[-1].get("posterior") if trials else state.get("prior")


def _recorded_next(state: Mapping[str, Any]) -> tuple[bool, Mapping[str, Any] | None]:
    """``(recorded, suggestion)``: whether the file records the suggestion M-BOA makes
    next in this state (``next`` of :func:`_current_summary`), and that suggestion (None
    once M-BOA has stopped)."""
    summary = _current_summary(state)
    if summary is None or "next" not in summary:
        return False, None
    return True, summary["next"]


def _stopped_error(state: Mapping[str, Any], summary: Mapping[str, Any]) -> SessionError:
    """``next``'s refusal once M-BOA has stopped (``summary``: :func:`_summary`'s keys)."""
    trials = state["trials"]
    best = trials[summary["best_trial"] - 1]
    why = _reason(MBOAConfig(**state["config"]), summary["stop_reason"],
                  summary["best_distance"], summary["max_mean"])
    return SessionError(f"M-BOA has stopped after {len(trials)} trials ({why}): the best is "
                        f"cell {tuple(best['cell'])} with {summary['best_distance']!r} m; "
                        f"export it with export-best, or undo the last trial")


def _recorded_status(state: Mapping[str, Any],
                     suggestion: Callable[[Mapping[str, Any]], Suggestion],
                     ) -> SessionStatus | None:
    """The status as the session file records it (``prior`` and each trial's
    ``posterior``), or None for a file of before those records."""
    trials = state["trials"]
    if not all("posterior" in t for t in trials) or (not trials and "prior" not in state):
        return None
    now = trials[-1]["posterior"] if trials else state["prior"]
    records = tuple(AdaptationSession._record(t, t["posterior"]["best_distance"],
                                              t["posterior"]["max_mean"]) for t in trials)
    config = MBOAConfig(**state["config"])
    pending = state["pending"]
    return SessionStatus(
        map_path=Path(state["map"]["path"]), num_elites=int(state["map"]["num_elites"]),
        config=config, trials=records,
        best=None if now["best_trial"] is None else records[now["best_trial"] - 1],
        max_mean=now["max_mean"],
        threshold=None if config.alpha is None else config.alpha * now["max_mean"],
        stop_reason=now["stop_reason"],
        pending=None if pending is None else suggestion(pending),
        posterior_best_cell=tuple(now["posterior_best_cell"]),
        posterior_best_mean=now["posterior_best_mean"],
        posterior_best_std=now["posterior_best_std"],
        episode_seconds=(state["episode"] or {}).get("seconds"))


# -- the session -------------------------------------------------------------------------

class AdaptationSession:
    """An M-BOA adaptation whose whole state lives in one directory (module docstring).

    Make one with :meth:`start`; reopen it (in another process, after a crash) with
    :meth:`open`. Each command (:meth:`next`, :meth:`tell`, :meth:`status`, :meth:`undo`,
    :meth:`export_best`) holds the directory, re-reads ``session.json``, checks the map's
    fingerprint, brings M-BOA up to date by replaying the trials where it needs the GP
    (a recording :meth:`tell`, :meth:`export_best`, and any command on a file of before
    the records; kept in memory between commands of one process while the file is
    unchanged; :meth:`next`, :meth:`status`, :meth:`undo` and a refused :meth:`tell` read
    the suggestion and the statuses the file records), acts, and writes the new state
    atomically before it returns.

    Args:
        session_dir: The session directory (see :meth:`open`).
    """

    def __init__(self, session_dir: str | os.PathLike) -> None:
        self._dir = Path(session_dir)
        self._state: dict[str, Any] | None = None
        self._columns: _MapColumns | None = None
        self._mboa: MBOA | None = None
        self._replayed: list[Any] | None = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def start(cls, map_dir: str | os.PathLike, session_dir: str | os.PathLike, *,
              preset: str = "paper", plugins: Sequence[str] = (),
              **overrides: Any) -> AdaptationSession:
        """Starts a session over the map saved at ``map_dir``.

        The map is read and fully verified once here (every file's CRC-32,
        :func:`mmprl_rl.archive.io.read_map`); later commands check its fingerprint.
        M-BOA's prior over the map is recorded too (``status`` shows it before a trial).

        Args:
            map_dir: A map saved by :meth:`mmprl_rl.archive.GridArchive.save`.
            session_dir: A new or empty directory for the session.
            preset: M-BOA preset, ``"paper"`` or ``"ite"``
                (:data:`~mmprl_rl.adaptation.PRESETS`).
            plugins: The modules or ``.py`` files that register the map's domain
                (``--plugin``), recorded for the commands that export a policy
                (:attr:`plugins`); the caller has imported them.
            **overrides: M-BOA options replacing the preset's (e.g. ``max_trials=20``,
                ``alpha=None``).

        Raises:
            SessionError: ``session_dir`` already holds a session or other files, or the
                map has no elites.
            ValueError, TypeError: A bad preset or option (the message names it).
            FileNotFoundError: No map at ``map_dir``.
            mmprl_rl.archive.ArchiveFormatError: ``map_dir`` holds no readable map.
        """
        from mmprl_rl.archive.grid import OPTIONAL_FIELDS, elite_fields
        from mmprl_rl.archive.io import read_map

        config = MBOAConfig.from_preset(preset, **overrides)
        session_dir, map_dir = Path(session_dir), Path(map_dir).resolve()
        directory = readable_dir(map_dir)
        if directory is None:
            raise FileNotFoundError(f"no map at {str(map_dir)!r}: the path does not exist")
        saved = read_map(directory, fields=elite_fields, verify=True,
                         optional=OPTIONAL_FIELDS)
        meta = saved.meta
        if meta["num_elites"] == 0:
            raise SessionError(f"map {str(map_dir)!r} has no elites: nothing to adapt with")
        columns = _read_columns(map_dir)
        prior = _summary(_new_mboa(columns, config), columns)
        state = {
            "magic": _MAGIC, "format_version": _VERSION,
            "map": {"path": str(map_dir), "sha256": _fingerprint(map_dir),
                    "domain": meta["domain"], "num_elites": int(meta["num_elites"]),
                    "grid_shape": list(meta["grid_shape"])},
            "preset": preset, "config": config.to_dict(),
            "episode": _episode_info(meta["domain"]),
            "plugins": [str(p) for p in plugins], "prior": prior,
            "trials": [], "pending": None, "started_at": time.time(),
        }
        session = cls(session_dir)
        with session._hold(create=True):
            if (session_dir / SESSION_FILE).exists():
                raise SessionError(f"{session_dir} already holds an adaptation session: "
                                   f"continue it (next, tell, status), or choose another "
                                   f"session directory (nothing was changed)")
            others = sorted(p.name for p in session_dir.iterdir() if p.name != ".lock")
            if others:
                raise SessionError(f"{session_dir} is not empty and holds no session (found "
                                   f"{others[:5]}): choose a new or empty directory")
            session._write(state)
        return session

    @classmethod
    def open(cls, session_dir: str | os.PathLike) -> AdaptationSession:
        """The session saved in ``session_dir``, checked (its file, the map's fingerprint,
        the replay of its trials).

        Raises:
            SessionError: No session there, an unreadable one, or the map changed.
        """
        session = cls(session_dir)
        with session._hold():
            session._load()
        return session

    # ------------------------------------------------------------------ properties
    @property
    def directory(self) -> Path:
        """The session directory."""
        return self._dir

    @property
    def map_path(self) -> Path:
        """The map's directory."""
        return Path(self._file_state()["map"]["path"])

    @property
    def config(self) -> MBOAConfig:
        """The M-BOA options."""
        return MBOAConfig(**self._file_state()["config"])

    @property
    def plugins(self) -> tuple[str, ...]:
        """The ``--plugin`` modules or files recorded at :meth:`start` (the map's domain
        needs them to export a policy); empty for a built-in domain."""
        return tuple(self._file_state().get("plugins", ()))

    @property
    def mboa(self) -> MBOA:
        """M-BOA as rebuilt from the recorded trials (with the pending suggestion, or the
        recorded next one, made).
        Changing it changes nothing on disk; the next command rebuilds it if needed."""
        self._loaded()
        assert self._mboa is not None
        return self._mboa

    # ------------------------------------------------------------------ commands
    def next(self, *, export: bool = True, formats: Sequence[str] | None = None,
             before_export: Callable[[], None] | None = None) -> Suggestion:
        """The elite to try next, recorded as pending.

        The suggestion is the one :meth:`start` or the last :meth:`tell` recorded (they ran
        the GP), so ``next`` needs neither torch nor GPyTorch unless it exports; the next
        recording :meth:`tell` replays the trials and checks it bit for bit. A session file
        of before that record is replayed here, with the GP. Calling it again before
        :meth:`tell` returns the same suggestion (and exports its policy if that was not
        done yet).

        Args:
            export: Export the elite's actor into ``<session>/policies/<cell>/`` with
                :func:`mmprl_rl.export.export_actor` (once per format; later calls reuse
                the files).
            formats: The export formats (None: the export module's default,
                ``("torch_export", "onnx")``, which imports it to know them).
            before_export: Called once just before a policy is exported (not when the
                files of an earlier call are reused): a command line imports the
                export's libraries and the map's domain plugins there, so a ``next``
                that reuses an export stays light.

        Raises:
            SessionError: The stopping rule has fired (the message gives the best cell).
            mmprl_rl.export.ExportError: The export failed (e.g. a missing ONNX package).
        """
        with self._hold():
            state = self._read_state()
            map_path = self._check_map(state)
            if self._replayed != _replay_key(state):
                self._mboa = None  # not M-BOA of this state (the file changed since)
            summary = _current_summary(state)
            if summary is None or "next" not in summary:  # a file of before the record:
                state = self._load()                       # replay it, with the GP
                assert self._mboa is not None and self._columns is not None
                summary = _summary(self._mboa, self._columns)  # the pending one, if any
            if state["pending"] is None and summary["next"] is None:
                raise _stopped_error(state, summary)
            pending = state["pending"] or {**summary["next"], "policy": {},
                                           "suggested_at": time.time()}
            if export and not self._exported(pending["policy"], formats, self._dir):
                if before_export is not None:
                    before_export()
                if self._columns is None:
                    self._columns = _read_columns(map_path)
                cell = tuple(pending["cell"])
                files = self._export(cell, self._dir / POLICY_DIR / _cell_name(cell), formats)
                pending = {**pending, "policy": {
                    **pending["policy"],
                    **{k: Path(p).relative_to(self._dir).as_posix() for k, p in files.items()}}}
            if pending != state["pending"]:
                self._write({**state, "pending": pending})
            return self._suggestion(pending)

    def tell(self, distance: float, *, force: bool = False) -> TrialRecord:
        """Records the distance measured for the pending suggestion.

        Args:
            distance: What the robot walked (m; finite; negative is backwards).
            force: Record a distance of more than :data:`PLAUSIBLE_FACTOR` times the
                map's best (at least 1 m) too; without it such a distance, most likely a
                length in cm or mm, is refused, since one such trial ends the session.

        Returns:
            The completed trial.

        Raises:
            SessionError: No pending suggestion (the message names the last recorded
                trial: after a ``tell`` that was killed, check it before telling again),
                a distance that is not a finite real number, or an implausible one.
        """
        value = _distance(distance)
        with self._hold():
            state = self._read_state()  # the refusals below need neither torch nor the GP
            map_best = float(np.max(_read_performance(self._check_map(state))))
            if abs(value) > PLAUSIBLE_FACTOR * max(map_best, 1.0) and not force:
                raise SessionError(
                    f"distance {value!r} m is more than {PLAUSIBLE_FACTOR:g} times the map's "
                    f"best ({map_best:.2f} m): a length in "
                    f"cm or mm? tell it in metres, or pass --force if the robot walked that "
                    f"far (nothing was recorded)")
            if state["pending"] is None:
                last = state["trials"][-1] if state["trials"] else None
                what = ("no trial is recorded yet" if last is None else
                        f"the last recorded trial is {last['trial']}: cell "
                        f"{tuple(last['cell'])}, {last['distance']!r} m")
                raise SessionError(f"no pending suggestion to tell a distance for ({what}); "
                                   f"run next first")
            state = self._load()
            pending = state["pending"]
            mboa = self._mboa
            assert mboa is not None and mboa.pending is not None
            observed = mboa.observe(value)
            trial = {**{k: pending[k] for k in _PENDING_KEYS}, "distance": value,
                     "told_at": time.time(), "posterior": _summary(mboa, self._columns)}
            new_state = {**state, "trials": [*state["trials"], trial], "pending": None}
            try:
                self._write(new_state)
            except BaseException:
                self._mboa = None  # it holds an observation that the disk does not
                raise
            return self._record(trial, observed.best_performance, observed.max_mean)

    def undo(self) -> TrialRecord:
        """Removes the last told trial; its suggestion becomes pending again (a suggestion
        made after it is dropped).

        Returns:
            The removed trial.

        Raises:
            SessionError: No trial to undo.
        """
        with self._hold():
            state = self._read_state()
            self._check_map(state)
            if not state["trials"]:
                raise SessionError("no trial to undo: nothing has been told yet")
            last = state["trials"][-1]
            new_state = {**state, "trials": state["trials"][:-1],
                         "pending": {k: last[k] for k in _PENDING_KEYS}}
            if "posterior" in last:  # as tell recorded it: the next replay checks it all
                after = last["posterior"]
                removed = self._record(last, after["best_distance"], after["max_mean"])
                self._mboa = None  # the file alone changes: the next command replays it
            else:  # a session file of before the summaries: replay with the GP
                state = self._load()
                observed = self._mboa.history[-1]
                removed = self._record(last, observed.best_performance, observed.max_mean)
                self._rebuild(new_state)  # checks that the replay suggests that cell again
            self._write(new_state)
            return removed

    def status(self) -> SessionStatus:
        """The trials, the best so far, the stopping rule's state, the posterior's best.

        Read from the session file alone (what ``tell`` recorded after each trial) when it
        holds those records; a file of before them is replayed with the GP.
        """
        with self._hold():
            state = self._read_state()
            self._check_map(state)
            recorded = _recorded_status(state, self._suggestion)
            if recorded is not None:
                return recorded
            state = self._load()
            mboa = self._mboa
            assert mboa is not None and self._columns is not None
            mean, std = mboa.posterior()
            top = int(mean.argmax())
            trials = tuple(self._record(t, h.best_performance, h.max_mean)
                           for t, h in zip(state["trials"], mboa.history, strict=True))
            best = None if mboa.best is None else trials[mboa.best.trial - 1]
            alpha = mboa.config.alpha
            pending = state["pending"]
            return SessionStatus(
                map_path=Path(state["map"]["path"]), num_elites=mboa.num_elites,
                config=mboa.config, trials=trials, best=best, max_mean=mboa.max_mean,
                threshold=None if alpha is None else alpha * mboa.max_mean,
                stop_reason=mboa.stop_reason,
                pending=None if pending is None else self._suggestion(pending),
                posterior_best_cell=tuple(int(c) for c in self._columns.cells[top]),
                posterior_best_mean=float(mean[top]), posterior_best_std=float(std[top]),
                episode_seconds=(state["episode"] or {}).get("seconds"))

    def export_best(self, out_dir: str | os.PathLike, *,
                    formats: Sequence[str] | None = None) -> dict[str, Path]:
        """Exports the actor of the best tested elite into ``out_dir`` (atomically; an
        earlier export there is replaced, a directory that holds anything else is
        refused) with :func:`mmprl_rl.export.export_actor`.

        Args:
            out_dir: The export directory.
            formats: As :meth:`next`.

        Returns:
            ``{format: model file, "policy": policy.json}``.

        Raises:
            SessionError: No trial has been told yet.
            mmprl_rl.export.ExportError: ``out_dir`` holds files that are not an
                export's (nothing is changed then), or the export failed.
        """
        from mmprl_rl.export import ExportError, not_an_export

        foreign = not_an_export(out_dir)
        if foreign:
            raise ExportError(f"{out_dir} holds files that are not an export's "
                              f"({', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''})"
                              f": choose an empty or new directory (nothing was changed)")
        with self._hold():
            self._load()
            best = self._mboa.best
            if best is None:
                raise SessionError("no trial has been told yet: there is no best elite to "
                                   "export (run next, try it, tell its distance)")
            return self._export(tuple(best.id), Path(out_dir), formats)

    # ------------------------------------------------------------------ internals
    @contextmanager
    def _hold(self, *, create: bool = False) -> Iterator[None]:
        """Holds the session directory (one command at a time) and clears the debris that
        killed writes left there."""
        if not create and not (self._dir / SESSION_FILE).is_file():
            raise SessionError(f"{self._dir} holds no adaptation session (no {SESSION_FILE})"
                               f": start one with start --map DIR --session {self._dir}")
        try:
            with hold_run_dir(self._dir):
                remove_debris(self._dir)
                remove_debris(self._dir / POLICY_DIR)
                yield
        except RunDirBusyError as err:
            owner = str(err).split("(pid ")[-1].split(")")[0]
            raise SessionBusyError(f"session {self._dir} is in use by another command (pid "
                               f"{owner}): wait for it to end") from None

    def _loaded(self) -> dict[str, Any]:
        if self._state is None or self._mboa is None:
            with self._hold():
                self._load()
        assert self._state is not None
        return self._state

    def _file_state(self) -> dict[str, Any]:
        """The session file as last read (read and checked now if it was not)."""
        if self._state is None:
            with self._hold():
                self._read_state()
        assert self._state is not None
        return self._state

    def _read_state(self) -> dict[str, Any]:
        """Reads ``session.json`` and checks every field (no map, no M-BOA, no torch)."""
        path = self._dir / SESSION_FILE
        try:
            state = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise SessionError(f"cannot read {path}: {err}") from err
        if not isinstance(state, dict) or state.get("magic") != _MAGIC:
            raise SessionError(f"{path} is not an adaptation session file")
        if state.get("format_version") != _VERSION:
            raise SessionError(f"{path} has session format version "
                               f"{state.get('format_version')!r}; this library reads "
                               f"version {_VERSION}")
        _check_state(state, path)
        self._state = state
        return state

    @staticmethod
    def _check_map(state: Mapping[str, Any]) -> Path:
        """The map's directory, after checking that its fingerprint is the one recorded.

        Raises:
            SessionError: The map is missing, unreadable, or changed on disk.
        """
        map_path = Path(state["map"]["path"])
        now = _fingerprint(map_path)
        if now != state["map"]["sha256"]:
            raise SessionError(f"map {str(map_path)!r} changed on disk since the session "
                               f"started (SHA-256 {now[:12]}... now, "
                               f"{state['map']['sha256'][:12]}... then): its trials were "
                               f"chosen on the old map; restore it, or start a new session")
        return map_path

    def _load(self) -> dict[str, Any]:
        """Reads ``session.json``, checks the map, and brings M-BOA up to date."""
        state = self._read_state()
        map_path = self._check_map(state)
        if self._columns is None:
            self._columns = _read_columns(map_path)
        if self._mboa is None or self._replayed != _replay_key(state):
            self._rebuild(state)
        self._state = state
        return state

    def _rebuild(self, state: Mapping[str, Any]) -> None:
        """A fresh M-BOA with ``state``'s trials replayed (and its pending suggested)."""
        columns = self._columns
        assert columns is not None
        mboa = _new_mboa(columns, MBOAConfig(**state["config"]))
        path = self._dir / SESSION_FILE
        trials, pending = state["trials"], state["pending"]
        upcoming = pending or _recorded_next(state)[1]
        records = [*trials, *([upcoming] if upcoming else [])]
        # where each suggestion is recorded: as the trial (or pending), and as the next
        # suggestion of the record before it (prior, trials[i - 1].posterior)
        wheres = [*(f"trials[{i}]" for i in range(len(trials))),
                  "pending" if pending else _next_where(len(trials))]
        befores = [state.get("prior"), *(t.get("posterior") for t in trials)]
        for i, record in enumerate(records):
            if mboa.done:
                why = _reason(mboa.config, mboa.stop_reason, mboa.best.performance,
                              mboa.max_mean)
                raise SessionError(f"{path}: trial {i + 1} is recorded after M-BOA stopped "
                                   f"({why})")
            made = _suggestion_record(mboa, columns)
            if made["cell"] != list(record["cell"]):
                raise SessionError(
                    f"{path}: replaying the trials, M-BOA suggests cell "
                    f"{tuple(made['cell'])} for trial {i + 1} but the session recorded "
                    f"{tuple(record['cell'])} (the file was edited, or the M-BOA code "
                    f"changed since the session started)")
            for where, seen in ((wheres[i], record),
                                (_next_where(i), (befores[i] or {}).get("next"))):
                key = None if seen is None else next(
                    (k for k in _SUGGESTION_KEYS if seen[k] != made[k]), None)
                if key is not None:
                    raise SessionError(
                        f"{path}: replaying the trials, M-BOA's suggestion for trial "
                        f"{i + 1} has {key} {made[key]!r} but the session recorded "
                        f"{where}.{key} {seen[key]!r} (the file was edited, or the M-BOA "
                        f"code changed since the session started)")
            if i < len(state["trials"]):
                observed = mboa.observe(float(record["distance"]))
                after = record.get("posterior")
                if after is not None and (
                        after["max_mean"], after["best_distance"], after["stop_reason"]) != (
                        observed.max_mean, observed.best_performance, mboa.stop_reason):
                    raise SessionError(
                        f"{self._dir / SESSION_FILE}: replaying the trials, M-BOA after "
                        f"trial {i + 1} expects {observed.max_mean!r} m at best and has "
                        f"{observed.best_performance!r} m as the best so far, but the "
                        f"session recorded {after['max_mean']!r} m and "
                        f"{after['best_distance']!r} m (the file was edited, or the M-BOA "
                        f"code changed since the session started)")
        self._mboa = mboa
        self._replayed = _replay_key(state)
        self._state = dict(state)

    def _write(self, state: Mapping[str, Any]) -> None:
        atomic_write_json(dict(state), self._dir / SESSION_FILE)
        self._state = dict(state)
        if self._mboa is not None:  # every caller has brought M-BOA to this state
            self._replayed = _replay_key(state)

    def _suggestion(self, pending: Mapping[str, Any]) -> Suggestion:
        return Suggestion(trial=int(pending["trial"]), cell=tuple(pending["cell"]),
                          predicted=pending["predicted"], std=pending["std"],
                          acquisition=pending["acquisition"],
                          map_performance=pending["map_performance"],
                          policy={k: self._dir / v for k, v in pending["policy"].items()})

    @staticmethod
    def _exported(policy: Mapping[str, str], formats: Sequence[str] | None,
                  root: Path) -> bool:
        """Whether ``policy`` (paths under ``root``) holds an intact export in every one
        of ``formats``: each model file as ``policy.json`` records its SHA-256 (a file
        deleted or changed since is exported again, from the checked map)."""
        if formats is None:
            from mmprl_rl.export import DEFAULT_FORMATS

            formats = DEFAULT_FORMATS
        if "policy" not in policy or not all(f in policy for f in formats):
            return False
        try:
            files = json.loads((root / policy["policy"]).read_text(encoding="utf-8"))["files"]
            for fmt in formats:
                data = (root / policy[fmt]).read_bytes()
                if files[fmt]["sha256"] != f"sha256:{hashlib.sha256(data).hexdigest()}":
                    return False
        except (OSError, ValueError, KeyError, TypeError):
            return False
        return True

    @staticmethod
    def _record(trial: Mapping[str, Any], best: float, max_mean: float) -> TrialRecord:
        return TrialRecord(trial=int(trial["trial"]), cell=tuple(trial["cell"]),
                           distance=trial["distance"], predicted=trial["predicted"],
                           std=trial["std"], best_distance=best, max_mean=max_mean)

    def _verify_elite(self, cell: tuple[int, ...]) -> None:
        """Checks the map's files that hold ``cell``'s elite against the size and CRC-32
        its ``meta.json`` records (:func:`mmprl_rl.map_files.verify_elite_files`).

        Raises:
            SessionError: A file differs (the message names it; nothing is exported).
        """
        columns = self._columns
        assert columns is not None
        slots = np.flatnonzero((columns.cells == np.asarray(cell)).all(axis=1))
        if slots.size != 1:
            raise SessionError(f"cell {cell} is not an elite of map {str(self.map_path)!r}")
        try:
            verify_elite_files(self.map_path, int(slots[0]))
        except MapFileError as err:
            raise SessionError(f"{err}: nothing was exported; restore the map from a copy, "
                               f"or start a new session on an intact map") from None

    def _export(self, cell: tuple[int, ...], out_dir: Path,
                formats: Sequence[str] | None) -> dict[str, Path]:
        """:func:`mmprl_rl.export.export_actor` of ``cell`` into ``out_dir`` (replaced)."""
        from mmprl_rl.archive import GridArchive
        from mmprl_rl.export import DEFAULT_FORMATS, export_actor

        # The record files' fingerprint was just checked, the CRC-32 of every file at
        # start; the files this elite is read from are checked again now (a snapshot
        # damaged since start would be exported as a wrong policy), the others by size.
        self._verify_elite(cell)
        archive = GridArchive.load(self.map_path, storage="memmap", verify=False)
        try:
            return export_actor(archive, cell, out_dir, formats=formats or DEFAULT_FORMATS,
                                overwrite=True, map_path=self.map_path)
        finally:
            archive.close()


def _replay_key(state: Mapping[str, Any]) -> list[Any]:
    """What M-BOA's state depends on: the (cell, distance) trials and the cell suggested
    for the next trial (pending, or recorded as the next suggestion: either way the
    replay makes it, :meth:`AdaptationSession._rebuild`)."""
    upcoming = state["pending"] or _recorded_next(state)[1]
    return [[list(t["cell"]), t["distance"]] for t in state["trials"]] + [
        None if upcoming is None else list(upcoming["cell"])]


def _next_where(trials: int) -> str:
    """Where the session file records the suggestion made after ``trials`` trials."""
    return "prior.next" if trials == 0 else f"trials[{trials - 1}].posterior.next"


def _reason(config: MBOAConfig, stop_reason: str | None, best_distance: float | None,
            max_mean: float) -> str:
    """Why M-BOA stopped, in words (``stop_reason`` and the numbers behind it)."""
    if stop_reason == "alpha":
        return (f"alpha: best {best_distance:.4g} m >= {config.alpha:g} x the best "
                f"predicted {max_mean:.4g} m")
    if stop_reason == "max_trials":
        return f"max_trials: {config.max_trials} trials"
    return str(stop_reason)


def _distance(value: Any) -> float:
    if isinstance(value, bool | np.bool_) or not isinstance(
        value, int | float | np.integer | np.floating
    ) or not math.isfinite(float(value)):
        raise SessionError(f"distance must be a finite real number (the metres walked), "
                           f"got {value!r}")
    return float(value)


def _bad(path: Path, field: str, value: Any, allowed: str) -> SessionError:
    """The one-line refusal of a session file's field (edited by hand or damaged)."""
    shown = repr(value) if not isinstance(value, dict | list) or len(repr(value)) < 60 \
        else f"{type(value).__name__} of {len(value)}"
    return SessionError(f"{path}: {field} is {shown}, allowed: {allowed} (the file was "
                        f"edited or damaged: restore that value, or start a new session)")


def _check_real(path: Path, field: str, value: Any, *, finite: bool = True) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or (
            finite and not math.isfinite(value)):
        raise _bad(path, field, value, "a finite real number" if finite else "a number")


def _check_cell(path: Path, field: str, value: Any, grid_shape: Sequence[int]) -> None:
    if not (isinstance(value, list) and len(value) == len(grid_shape) and all(
            isinstance(c, int) and not isinstance(c, bool) and 0 <= c < n
            for c, n in zip(value, grid_shape, strict=True))):
        raise _bad(path, field, value, f"{len(grid_shape)} integer grid coordinates, each "
                                       f"from 0 to bins - 1 of the grid {tuple(grid_shape)}")


def _check_record(path: Path, where: str, record: Any, number: int,
                  grid_shape: Sequence[int], keys: Sequence[str]) -> None:
    """A trial, the pending suggestion or a recorded next suggestion of a session file,
    with the entries ``keys`` (of :data:`_PENDING_KEYS`, ``distance`` and ``told_at``)."""
    if not isinstance(record, dict):
        raise _bad(path, where, record, f"an object with {', '.join(keys)}")
    missing = [k for k in keys if k not in record]
    if missing:
        raise _bad(path, f"{where}.{missing[0]}", None, "a value (the entry is missing)")
    if record["trial"] != number or isinstance(record["trial"], bool):
        raise _bad(path, f"{where}.trial", record["trial"], f"{number} (trials are numbered "
                                                            f"1, 2, ... in order)")
    _check_cell(path, f"{where}.cell", record["cell"], grid_shape)
    for key in ("predicted", "std", "acquisition", "map_performance", "suggested_at",
                "distance", "told_at"):
        if key in keys:
            _check_real(path, f"{where}.{key}", record[key])
    policy = record.get("policy", {})
    if not (isinstance(policy, dict) and all(
            isinstance(k, str) and isinstance(v, str) for k, v in policy.items())):
        raise _bad(path, f"{where}.policy", policy,
                   "an object of format names to file paths in the session directory")


def _check_state(state: Mapping[str, Any], path: Path) -> None:
    """Checks every field of a session file that the commands use, so that a file edited
    by hand or damaged (a NaN distance, an alpha of 2, a missing entry) is one
    :class:`SessionError` naming the field, its value and what is allowed.

    Raises:
        SessionError: The first bad field.
    """
    entry = state.get("map")
    if not isinstance(entry, dict):
        raise _bad(path, "map", entry, "an object with path, sha256 and grid_shape")
    for key in ("path", "sha256"):
        if not isinstance(entry.get(key), str) or not entry[key]:
            raise _bad(path, f"map.{key}", entry.get(key), "a non-empty string")
    grid_shape = entry.get("grid_shape")
    if not (isinstance(grid_shape, list) and grid_shape and all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in grid_shape)):
        raise _bad(path, "map.grid_shape", grid_shape, "a list of bin counts >= 1")
    config = state.get("config")
    fields = [f.name for f in dataclasses.fields(MBOAConfig)]
    if not isinstance(config, dict):
        raise _bad(path, "config", config, f"an object with {', '.join(fields)}")
    for name in fields:
        if name not in config:
            raise _bad(path, f"config.{name}", None, "a value (the entry is missing)")
    unknown = sorted(set(config) - set(fields))
    if unknown:
        raise _bad(path, f"config.{unknown[0]}", config[unknown[0]],
                   f"only the M-BOA options {', '.join(fields)}")
    try:
        MBOAConfig(**config)
    except (TypeError, ValueError) as err:
        name = next((f for f in fields if f"option {f}" in str(err)), None)
        if name is None:
            raise SessionError(f"{path}: config: {err}") from None
        allowed = str(err).split("allowed")[-1].strip(" :") if "allowed" in str(err) \
            else str(err).split(" must be ")[-1].split(", got")[0]
        raise _bad(path, f"config.{name}", config[name], allowed) from None
    episode = state.get("episode")
    if episode is not None:
        seconds = episode.get("seconds") if isinstance(episode, dict) else episode
        if isinstance(seconds, bool) or not isinstance(seconds, int | float) or not (
                math.isfinite(seconds) and seconds > 0):
            raise _bad(path, "episode.seconds", seconds, "a finite number of seconds > 0, "
                                                         "or episode null")
    trials = state.get("trials")
    if not isinstance(trials, list):
        raise _bad(path, "trials", trials, "a list of the told trials")
    for i, trial in enumerate(trials):
        _check_record(path, f"trials[{i}]", trial, i + 1, grid_shape,
                      (*_PENDING_KEYS, "distance", "told_at"))
    pending = state.get("pending")
    if pending is not None:
        _check_record(path, "pending", pending, len(trials) + 1, grid_shape, _PENDING_KEYS)
    if isinstance(entry.get("num_elites"), bool) or not isinstance(
            entry.get("num_elites"), int) or entry["num_elites"] < 1:
        raise _bad(path, "map.num_elites", entry.get("num_elites"), "an integer >= 1")
    summaries = [("prior", 0, state["prior"])] if "prior" in state else []
    summaries += [(f"trials[{i}].posterior", i + 1, t["posterior"])
                  for i, t in enumerate(trials) if "posterior" in t]
    for where, told, summary in summaries:  # none in a file of before the records
        _check_summary(path, where, summary, told, grid_shape)
        _check_next(path, where, summary, told, grid_shape)
    recorded, upcoming = _recorded_next(state)
    if recorded and pending is not None:  # next hands out the pending one without the GP
        where = _next_where(len(trials))
        if upcoming is None:
            raise _bad(path, "pending", pending, f"null: M-BOA stopped after trial "
                                                 f"{len(trials)} ({where} is null)")
        key = next((k for k in _SUGGESTION_KEYS if pending[k] != upcoming[k]), None)
        if key is not None:
            raise _bad(path, f"pending.{key}", pending[key],
                       f"{upcoming[key]!r}, as {where}.{key} records M-BOA's suggestion")
    plugins = state.get("plugins", [])
    if not (isinstance(plugins, list) and all(isinstance(p, str) and p for p in plugins)):
        raise _bad(path, "plugins", plugins, "a list of module names or .py file paths")


def _check_summary(path: Path, where: str, summary: Any, trials: int,
                   grid_shape: Sequence[int]) -> None:
    """M-BOA's record after ``trials`` trials (``trials[i].posterior``, ``prior``)."""
    if not isinstance(summary, dict):
        raise _bad(path, where, summary, f"an object with {', '.join(_SUMMARY_KEYS)}")
    missing = [k for k in _SUMMARY_KEYS if k not in summary]
    if missing:
        raise _bad(path, f"{where}.{missing[0]}", None, "a value (the entry is missing)")
    for key in ("max_mean", "posterior_best_mean", "posterior_best_std"):
        _check_real(path, f"{where}.{key}", summary[key])
    _check_cell(path, f"{where}.posterior_best_cell", summary["posterior_best_cell"],
                grid_shape)
    if summary["stop_reason"] not in _STOP_REASONS:
        raise _bad(path, f"{where}.stop_reason", summary["stop_reason"],
                   "null, 'alpha', 'max_trials' or 'exhausted'")
    if trials == 0:
        for key in ("best_distance", "best_trial", "stop_reason"):
            if summary[key] is not None:
                raise _bad(path, f"{where}.{key}", summary[key], "null (no trial yet)")
        return
    _check_real(path, f"{where}.best_distance", summary["best_distance"])
    best = summary["best_trial"]
    if isinstance(best, bool) or not isinstance(best, int) or not 1 <= best <= trials:
        raise _bad(path, f"{where}.best_trial", best, f"a trial number from 1 to {trials}")


def _check_next(path: Path, where: str, summary: Mapping[str, Any], trials: int,
                grid_shape: Sequence[int]) -> None:
    """The suggestion ``summary`` (checked by :func:`_check_summary`) records for trial
    ``trials + 1``, if it records one (a file of before the record does not): an object
    while M-BOA goes on, null once it has stopped."""
    if "next" not in summary:
        return
    if summary["stop_reason"] is not None:
        if summary["next"] is not None:
            raise _bad(path, f"{where}.next", summary["next"],
                       f"null (M-BOA stopped: {summary['stop_reason']})")
        return
    _check_record(path, f"{where}.next", summary["next"], trials + 1, grid_shape,
                  _SUGGESTION_KEYS)


def _episode_info(domain: str) -> dict[str, float] | None:
    """How long one trial runs: the domain's episode length x control period."""
    try:
        from domains.common import load_domain

        module = load_domain(domain)
        steps, dt = int(module.EPISODE_STEPS), float(module.CONTROL_TIMESTEP)
    except (ImportError, ValueError, AttributeError):
        return None
    return {"steps": steps, "control_timestep": dt, "seconds": steps * dt}
