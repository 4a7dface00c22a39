"""What policy-gradient children add to the driver's work of a map-creation round.

    python benchmarks/bench_policy_gradient_round.py \
        --checkpoint runs/walker_demo_pg8_s0/checkpoints/round_00000503 --rounds 8

Loads the map and the emitter state of a run made with policy-gradient children
(``emitter.policy_gradient.offspring > 0``), then times the driver's part of a round
(``MMPRLEmitter``'s evaluation of the round's children and re-measures, the
policy-gradient steps and the shared critic's block; the agents are not run) with the
run's settings and with ``policy_gradient.offspring = 0``, one after the other in this
process, one thread, and prints both and their ratio. The map is not changed.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


class _NoAgents:
    """A backend whose agents are never run (only the driver's work is timed)."""

    def run_iteration(self, starts: Any) -> Any:
        raise RuntimeError("the agents are not part of this benchmark")

    def state_dict(self, *, include_replay: bool = False) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        return None

    def close(self) -> None:
        return None


def driver_seconds(config: Any, state: dict[str, Any], archive: Any, *, rounds: int,
                   first_round: int) -> tuple[float, int]:
    """Mean seconds of the driver's work of a round, and the candidates it makes."""
    from mmprl_rl.emitters import MMPRLEmitter

    emitter = MMPRLEmitter(config, backend=lambda run: _NoAgents())
    try:
        if emitter.policy_gradient is not None:
            emitter.policy_gradient.load_state_dict(state["policy_gradient"])
        if emitter.offspring is not None:
            emitter.offspring.load_state_dict(state["iso_line"])
        total, made = 0.0, 0
        for k in range(rounds):
            children = emitter.offspring.propose(archive) if emitter.offspring else None
            start = time.perf_counter()
            parts, _, _ = emitter._driver_work(archive, children, first_round + k)
            total += time.perf_counter() - start
            made = sum(len(p) for p in parts)
        return total / rounds, made
    finally:
        emitter.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True,
                        help="a checkpoint directory (with state.pt and map/) of a run "
                             "with policy-gradient children")
    parser.add_argument("--rounds", type=int, default=8)
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error(f"--rounds must be >= 1, got {args.rounds}")
    if not (args.checkpoint / "state.pt").is_file():
        parser.error(f"--checkpoint {args.checkpoint}: no state.pt there")
    import torch

    from mmprl_rl.archive import GridArchive
    from mmprl_rl.qd import RunConfig

    torch.set_num_threads(1)
    state = torch.load(args.checkpoint / "state.pt", weights_only=False)
    config = RunConfig.from_dict(state["config"])
    gradient = getattr(config.emitter, "policy_gradient", None)
    if gradient is None or gradient.offspring < 1:
        parser.error(f"--checkpoint {args.checkpoint}: the run has no policy-gradient "
                     f"children (emitter.policy_gradient.offspring 0)")
    archive = GridArchive.load(args.checkpoint / "map", expected_domain=config.domain)
    without = config.replace(emitter=config.emitter.replace(
        policy_gradient=gradient.replace(offspring=0)))
    first = int(state["iteration"]) + 1
    on, made_on = driver_seconds(config, state["emitter"], archive, rounds=args.rounds,
                                 first_round=first)
    off, made_off = driver_seconds(without, state["emitter"], archive, rounds=args.rounds,
                                   first_round=first)
    print(f"driver work of a round, {args.rounds} rounds on {len(archive)} elites: "
          f"{on:.2f} s with policy-gradient children ({made_on} candidates), {off:.2f} s "
          f"without ({made_off}): {on / off:.2f} times")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
