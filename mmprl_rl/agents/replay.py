"""Replay sampling with a guaranteed share of the newest episode (paper Sec. IV-D).

The paper: "For every 1000 time steps, we update the parameters for 1000 (s, a, r, s')
tuples in the replay buffer with batch size 1 [...]. The transitions are selected
randomly, but we ensure that at least 5% of the transitions are from the newest episode."

:class:`NewestEpisodeSampler` is a TorchRL :class:`~torchrl.data.replay_buffers.Sampler`
that makes this precise. Let ``f`` be ``fraction`` and ``B`` the logical batch size (one
update's batch). Every draw is either *forced* (uniform over the transitions of the newest
episode) or *free* (uniform over the whole buffer, the newest episode included). Which
draws are forced is a deterministic schedule over the draw counter ``t`` (counted from the
last :meth:`~NewestEpisodeSampler.start_block`, i.e. from the start of the update block):

* ``f * B >= 1`` (e.g. ``B = 256``): every batch holds exactly ``ceil(f * B)`` forced draws
  (13 of 256 for ``f = 0.05``), so every batch and every block of batches is at least a
  fraction ``f`` newest-episode transitions.
* ``f * B < 1`` (e.g. the paper's ``B = 1``): draw ``t`` is forced iff
  ``ceil(f * (t + 1)) > ceil(f * t)``. Then the first ``n`` draws of a block hold exactly
  ``ceil(f * n) >= f * n`` forced draws (50 of the paper's 1000), and *any* ``L``
  consecutive draws, across block boundaries too, hold at least ``floor(f * L)`` (for
  ``f = 0.05``: draws 0, 20, 40, ... are forced, one in every window of 20).

Free draws may hit the newest episode too, so the true share is a little above ``f``. The
free draws are i.i.d. uniform over the buffer and independent of the forced ones; the
sampler reports which draws were forced in ``info["newest"]``.

"Newest episode" (``newest="completed"``, the default) is the last *completed* episode,
i.e. the transitions from the start of the most recent finished episode up to its terminal
(``done``) transition; before any episode has completed it is the running one. Why not the
running episode: right after a reset it holds a handful of transitions, and 5% of the
block's updates would replay those few over and over, while the last completed episode is
a whole trajectory of a recent policy (in the paper's loop, with 1000-step episodes and
1000-step blocks, exactly the episode just collected). ``newest="current"`` selects the
episode of the most recently written transition instead (running or just finished).

Requirements: the buffer holds one time-ordered stream of transitions (one environment,
or one agent of a batched environment), written by a round-robin writer (TorchRL's default
:class:`~torchrl.data.replay_buffers.RoundRobinWriter`) into a 1-D storage. Episode ends are
read from the stored ``done_key`` (TorchRL's ``("next", "done")``, terminated or
truncated). The sampler checks the writer's indices and raises if they are not round-robin.

Each agent's buffer (:func:`agent_replay_buffer`) is a TorchRL
:class:`~torchrl.data.ReplayBuffer` over a :class:`~torchrl.data.LazyTensorStorage` with
this sampler and the agent's own generator; :func:`extend_quietly` writes to it without
the INFO line TorchRL logs when a lazy storage allocates (one per agent at every start).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import Sampler
from torchrl.data.replay_buffers.storages import Storage

__all__ = ["NewestEpisodeSampler", "agent_replay_buffer", "extend_quietly", "forced_counts"]

_NEWEST_MODES = ("completed", "current")


def _ceil_mul(frac: Fraction, n: torch.Tensor | int) -> torch.Tensor | int:
    """``ceil(frac * n)`` in exact integer arithmetic (no float rounding at 0.05 * 20)."""
    return -((-frac.numerator * n) // frac.denominator)


def forced_counts(fraction: float, batch_size: int, num_batches: int, *,
                  start: int = 0) -> torch.Tensor:
    """Number of forced (newest-episode) draws in each of ``num_batches`` batches.

    This is the schedule of :class:`NewestEpisodeSampler` (see the module docstring),
    exposed so that tests and other samplers can rely on the same rule.

    Args:
        fraction: The guaranteed share ``f`` in ``[0, 1]``.
        batch_size: Draws per batch ``B`` (one update's batch).
        num_batches: Number of consecutive batches.
        start: Draw counter at the first batch (draws since the block start).

    Returns:
        An int64 tensor of shape ``[num_batches]``.
    """
    frac = _as_fraction(fraction)
    if frac * batch_size >= 1:
        return torch.full((num_batches,), int(_ceil_mul(frac, batch_size)), dtype=torch.long)
    ends = start + batch_size * torch.arange(num_batches + 1, dtype=torch.long)
    cum = _ceil_mul(frac, ends)
    return cum[1:] - cum[:-1]


def _as_fraction(fraction: float) -> Fraction:
    if not 0.0 <= float(fraction) <= 1.0:
        raise ValueError(f"newest-episode fraction must be in [0, 1], got {fraction}")
    return Fraction(float(fraction)).limit_denominator(1_000_000)


class NewestEpisodeSampler(Sampler):
    """Uniform replay sampling with at least a ``fraction`` of newest-episode draws.

    Args:
        fraction: Guaranteed share of draws from the newest episode (paper: 0.05).

    Keyword Args:
        batch_size: The logical batch size ``B`` of one update. A call that samples
            ``k * B`` items is treated as ``k`` consecutive batches of ``B`` (so a whole
            block of updates can be drawn in one call, identical to ``k`` calls). ``None``
            (default): each call is one batch.
        newest: ``"completed"`` (default) or ``"current"``; see the module docstring.
        done_key: Where the stored transitions flag an episode end.

    Examples:
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(10_000),
        ...                   sampler=NewestEpisodeSampler(0.05, batch_size=1))
        >>> rb.sampler.start_block()  # at the start of each block of updates
        >>> block = rb.sample(1000)   # == 1000 consecutive batches of 1
    """

    requires_shared_state = True

    def __init__(self, fraction: float = 0.05, *, batch_size: int | None = None,
                 newest: Literal["completed", "current"] = "completed",
                 done_key: NestedKey = ("next", "done")) -> None:
        self._frac = _as_fraction(fraction)
        self.fraction = float(fraction)
        if batch_size is not None and int(batch_size) < 1:
            raise ValueError(f"NewestEpisodeSampler batch_size must be >= 1 or None, "
                             f"got {batch_size}")
        self.batch_size = None if batch_size is None else int(batch_size)
        if newest not in _NEWEST_MODES:
            raise ValueError(f"NewestEpisodeSampler newest must be one of {_NEWEST_MODES}, "
                             f"got {newest!r}")
        self.newest = newest
        self.done_key = done_key
        self._empty()

    # -- bookkeeping --------------------------------------------------------------------
    def _empty(self) -> None:
        self._written = 0          # transitions written so far (global write number)
        self._cur_start = 0        # write number where the running episode started
        self._last_complete: tuple[int, int] | None = None  # [start, end) write numbers
        self._pending: list[torch.Tensor] = []  # storage indices not yet scanned for done
        self._drawn = 0            # draws since start_block()

    def start_block(self) -> None:
        """Marks the start of a block of updates (the schedule's draw counter restarts)."""
        self._drawn = 0

    def add(self, index: int) -> None:
        """Records one written storage index (the replay buffer calls this on add)."""
        self._pending.append(torch.as_tensor(index, dtype=torch.long).reshape(1))

    def extend(self, index: torch.Tensor) -> None:
        """Records written storage indices, in time order (called by the buffer)."""
        index = torch.as_tensor(index, dtype=torch.long)
        if index.ndim != 1:
            raise ValueError(f"NewestEpisodeSampler needs a 1-D storage (one time-ordered "
                             f"stream of transitions), got write indices of shape "
                             f"{tuple(index.shape)}")
        self._pending.append(index.clone())

    def _sync(self, storage: Storage) -> None:
        """Scans the transitions written since the last call for episode ends."""
        if not self._pending:
            return
        index = torch.cat(self._pending)
        self._pending = []
        capacity = int(storage.max_size)
        expected = (self._written + torch.arange(index.numel())) % capacity
        if not torch.equal(index, expected):
            raise RuntimeError(
                "NewestEpisodeSampler needs a round-robin writer (TorchRL's default "
                f"RoundRobinWriter); got write indices {index[:8].tolist()}... where "
                f"{expected[:8].tolist()}... were expected")
        # Only the last `capacity` writes are still in the storage.
        keep = min(index.numel(), capacity)
        first = self._written + index.numel() - keep
        done = storage.get(index[-keep:]).get(self.done_key)
        done = done.reshape(keep, -1).any(-1)
        ends = torch.nonzero(done).squeeze(-1)
        if ends.numel():
            last_end = first + int(ends[-1]) + 1
            if ends.numel() > 1:
                start = first + int(ends[-2]) + 1
            else:
                start = self._cur_start
            self._last_complete = (start, last_end)
            self._cur_start = last_end
        self._written += index.numel()

    def newest_range(self, storage: Storage) -> tuple[int, int]:
        """The newest episode as a ``[start, end)`` range of global write numbers.

        Write number ``w`` lives at storage index ``w % storage.max_size``. The range is
        clipped to the transitions still in the buffer.
        """
        self._sync(storage)
        if self._written == 0:
            raise RuntimeError("Cannot sample from an empty storage.")
        oldest = max(0, self._written - int(storage.max_size))
        current = (max(self._cur_start, oldest), self._written)
        completed = None
        if self._last_complete is not None:
            start, end = self._last_complete
            if end > oldest:
                completed = (max(start, oldest), end)
        if self.newest == "current":
            return current if current[1] > current[0] else completed  # type: ignore[return-value]
        return completed if completed is not None else current

    def newest_indices(self, storage: Storage) -> torch.Tensor:
        """Storage indices of the newest episode's transitions, oldest first."""
        start, end = self.newest_range(storage)
        return torch.arange(start, end) % int(storage.max_size)

    # -- sampling -----------------------------------------------------------------------
    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        """Draws ``batch_size`` indices honouring the newest-episode guarantee."""
        if storage.ndim != 1:
            raise ValueError(f"NewestEpisodeSampler needs a 1-D storage, got ndim="
                             f"{storage.ndim}")
        total = int(batch_size)
        per = self.batch_size or total
        if total % per:
            raise ValueError(f"NewestEpisodeSampler(batch_size={per}) can only draw whole "
                             f"batches, got a request of {total} items")
        start, end = self.newest_range(storage)
        size = len(storage)
        num_batches = total // per
        counts = forced_counts(self.fraction, per, num_batches, start=self._drawn)
        # forced draws take the first `count` slots of each batch
        slot = torch.arange(per).expand(num_batches, per)
        forced = (slot < counts.unsqueeze(-1)).reshape(total)
        index = torch.randint(0, size, (total,), generator=self._rng)
        n_forced = int(counts.sum())
        if n_forced:
            newest = start + torch.randint(0, end - start, (n_forced,), generator=self._rng)
            index[forced] = newest % int(storage.max_size)
        self._drawn += total
        return index, {"newest": forced}

    # -- state --------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Options, episode bookkeeping and block position, for checkpoints."""
        return {
            "fraction": self.fraction,
            "batch_size": self.batch_size,
            "newest": self.newest,
            "written": self._written,
            "cur_start": self._cur_start,
            "last_complete": self._last_complete,
            "pending": torch.cat(self._pending) if self._pending else torch.zeros(
                0, dtype=torch.long),
            "drawn": self._drawn,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restores :meth:`state_dict` (the options must match)."""
        for key in ("fraction", "batch_size", "newest"):
            if state_dict[key] != getattr(self, key):
                raise ValueError(f"NewestEpisodeSampler state has {key}={state_dict[key]!r},"
                                 f" this sampler has {getattr(self, key)!r}")
        self._written = int(state_dict["written"])
        self._cur_start = int(state_dict["cur_start"])
        last = state_dict["last_complete"]
        self._last_complete = None if last is None else (int(last[0]), int(last[1]))
        pending = torch.as_tensor(state_dict["pending"], dtype=torch.long)
        self._pending = [pending.clone()] if pending.numel() else []
        self._drawn = int(state_dict["drawn"])

    def dumps(self, path: str | Path) -> None:
        """Saves :meth:`state_dict` under the directory ``path`` (TorchRL buffer dumps)."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), path / "sampler_state.pt")

    def loads(self, path: str | Path) -> None:
        """Loads what :meth:`dumps` wrote."""
        self.load_state_dict(torch.load(Path(path) / "sampler_state.pt", weights_only=False))

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(fraction={self.fraction}, batch_size={self.batch_size},"
                f" newest={self.newest!r})")


def agent_replay_buffer(capacity: int, *, fraction: float, batch_size: int,
                        newest: Literal["completed", "current"], generator: torch.Generator
                        ) -> ReplayBuffer:
    """One agent's replay buffer: ``capacity`` transitions, the newest-episode sampler.

    Args:
        capacity: Transitions kept (``DDPGConfig.buffer_size``); the storage allocates
            them at the first write.

    Keyword Args:
        fraction, batch_size, newest: The :class:`NewestEpisodeSampler` options.
        generator: The agent's replay generator (all sampling draws from it).
    """
    return ReplayBuffer(storage=LazyTensorStorage(capacity),
                        sampler=NewestEpisodeSampler(fraction, batch_size=batch_size,
                                                     newest=newest),
                        generator=generator)


def extend_quietly(buffer: ReplayBuffer, data: TensorDictBase) -> None:
    """``buffer.extend(data)``, without TorchRL's INFO line when the storage allocates.

    A :class:`~torchrl.data.LazyTensorStorage` logs ``Initialized LazyTensorStorage with
    ... shape`` at INFO level on its first write; with one buffer per agent, a run would
    open with a screen of them. Only that first write runs with the ``torchrl`` logger at
    WARNING (if it was at INFO); warnings and every other write are left alone.
    """
    if len(buffer):
        buffer.extend(data)
        return
    with _torchrl_info_muted():
        buffer.extend(data)


@contextlib.contextmanager
def _torchrl_info_muted() -> Iterator[None]:
    logger = logging.getLogger("torchrl")
    level = logger.level
    if logger.getEffectiveLevel() == logging.INFO:
        logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(level)
