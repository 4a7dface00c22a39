"""DDPG update throughput for n agents: separate TorchRL agents vs one batched ensemble.

Map creation (paper Sec. III-C) runs 8 DDPG agents side by side. This measures agent-updates
per second (one agent's one gradient update = 1) for:

* ``lone``: ONE :class:`~mmprl_rl.agents.DDPGAgent` block (TorchRL DDPGLoss + fused Adam +
  SoftUpdate): the straightforward one-agent-at-a-time loop, the baseline of the ratios;
* ``(a) 8 x DDPGAgent``: ``train_block`` of n separate agents, one after the other;
* ``(b) ensemble bmm``: :class:`~mmprl_rl.agents.DDPGEnsemble` (stacked parameters, one
  ``baddbmm`` per layer, one fused Adam) - what map creation uses;
* ``(b') ensemble vmap``: the same ensemble with ``torch.vmap(functional_call)`` over the
  real modules instead of ``baddbmm``;
* ``(c) ensemble bmm compiled``: the ensemble with ``torch.compile`` of its per-update loss
  (``--compile``; the first call compiles for tens of seconds, not counted).

It also reports whether TorchRL's DDPGLoss runs over ``tensordict.nn.EnsembleModule``.

Usage::

    .venv/bin/python benchmarks/bench_ddpg_update.py [--agents 8] [--nets walker2d hexapod]
        [--batch 1 256] [--seconds 2] [--compile]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tensordict import TensorDict  # noqa: E402
from torch.func import functional_call, vmap  # noqa: E402

from mmprl_rl.agents import DDPGAgent, DDPGConfig, DDPGEnsemble  # noqa: E402
from mmprl_rl.agents.batched import ddpg_losses, to_module_layout  # noqa: E402
from mmprl_rl.networks import NETWORK_PRESETS, ActorNet, CriticNet, NetworkConfig  # noqa: E402


def fake_stream(nc: NetworkConfig, steps: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    done = torch.zeros(steps, 1, dtype=torch.bool)
    done[999::1000] = True
    return TensorDict({
        "observation": torch.randn(steps, nc.obs_dim, generator=g),
        "action": torch.rand(steps, nc.action_dim, generator=g) * 2 - 1,
        ("next", "observation"): torch.randn(steps, nc.obs_dim, generator=g),
        ("next", "reward"): torch.randn(steps, 1, generator=g),
        ("next", "done"): done, ("next", "terminated"): done.clone(),
    }, [steps])


def timed(fn, updates_per_call: int, seconds: float) -> float:
    """Calls ``fn`` once to warm up, then until ``seconds`` pass; returns updates/s."""
    fn()
    calls, start = 0, time.perf_counter()
    while True:
        fn()
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return calls * updates_per_call / elapsed


def updates_for(seconds: float, rate_guess: float) -> int:
    return max(5, int(seconds * rate_guess / 4))


def use_vmap(ens: DDPGEnsemble, nc: NetworkConfig) -> DDPGEnsemble:
    """Swaps the ensemble's baddbmm networks for vmap(functional_call) over the modules."""
    with torch.device("meta"):
        actor_t, critic_t = ActorNet(nc), CriticNet(nc)
    actor_v = vmap(lambda p, x: functional_call(actor_t, p, (x,)))
    critic_v = vmap(lambda p, x, a: functional_call(critic_t, p, (x, a)))
    ens.batched_actor = lambda p, x: actor_v(to_module_layout(p), x)
    ens.batched_critic = lambda p, x, a: critic_v(to_module_layout(p), x, a)
    return ens


def compiled_losses():
    """Context: the ensemble's per-update loss function replaced by a compiled one."""
    import contextlib

    import mmprl_rl.agents.ensemble as ensemble_module

    @contextlib.contextmanager
    def patch():
        original = ensemble_module.ddpg_losses
        ensemble_module.ddpg_losses = torch.compile(ddpg_losses, dynamic=False)
        try:
            yield
        finally:
            ensemble_module.ddpg_losses = original
    return patch()


def torchrl_ensemble_check(nc: NetworkConfig, n: int) -> str:
    from tensordict.nn import EnsembleModule
    from torchrl.objectives import DDPGLoss, ValueEstimators

    from mmprl_rl.networks import build_actor, build_critic

    actor = EnsembleModule(build_actor(nc), num_copies=n, expand_input=False)
    critic = EnsembleModule(build_critic(nc), num_copies=n, expand_input=False)
    td = fake_stream(nc, 4 * n, 0).reshape(n, 4)
    try:
        loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
        loss.make_value_estimator(ValueEstimators.TD0, gamma=0.99)
        loss(td)
    except Exception as err:  # noqa: BLE001 - we report whatever it raises
        return f"fails: {type(err).__name__}: {err}"
    return "runs"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--agents", type=int, default=8)
    parser.add_argument("--nets", nargs="+", default=["walker2d", "hexapod"],
                        choices=sorted(NETWORK_PRESETS))
    parser.add_argument("--batch", nargs="+", type=int, default=[1, 256])
    parser.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    parser.add_argument("--compile", action="store_true", help="also measure (c)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    n = args.agents
    print(f"torch {torch.__version__}, {args.threads} thread(s), n = {n} agents; "
          "agent-updates/s (ratio vs the lone TorchRL agent)")
    print("TorchRL DDPGLoss over EnsembleModule:",
          torchrl_ensemble_check(NETWORK_PRESETS["walker2d"], n))
    for net in args.nets:
        nc = NETWORK_PRESETS[net]
        for batch in args.batch:
            guess = {(1, "walker2d"): 300, (256, "walker2d"): 200, (1, "hexapod"): 150,
                     (256, "hexapod"): 20}.get((batch, net), 100)
            updates = updates_for(args.seconds, guess)
            cfg = DDPGConfig(batch_size=batch, updates_per_block=updates, buffer_size=4000)
            rows: list[tuple[str, float]] = []
            agents = [DDPGAgent(cfg, nc, seed=i) for i in range(n)]
            for i, agent in enumerate(agents):
                agent.observe(fake_stream(nc, 2000, i))
            lone = timed(agents[0].train_block, updates, args.seconds)
            rows.append(("lone DDPGAgent (baseline)", lone))

            def all_agents(agents=agents) -> None:
                for agent in agents:
                    agent.train_block()

            rows.append((f"(a) {n} x DDPGAgent", timed(all_agents, n * updates, args.seconds)))
            ens_updates = updates_for(args.seconds, guess * 20)
            ecfg = cfg.replace(updates_per_block=ens_updates)
            ens = DDPGEnsemble(ecfg, nc, n, seed=0)
            ens.observe(torch.stack([fake_stream(nc, 2000, i) for i in range(n)]))
            rows.append(("(b) ensemble bmm", timed(ens.train_block, n * ens_updates,
                                                   args.seconds)))
            ens_v = use_vmap(DDPGEnsemble(ecfg, nc, n, seed=0), nc)
            ens_v.observe(torch.stack([fake_stream(nc, 2000, i) for i in range(n)]))
            rows.append(("(b') ensemble vmap", timed(ens_v.train_block, n * ens_updates,
                                                     args.seconds)))
            if args.compile:
                with compiled_losses():
                    start = time.perf_counter()
                    ens.train_block()
                    print(f"  (compiling {net}, batch {batch}: "
                          f"{time.perf_counter() - start:.0f} s)")
                    rows.append(("(c) ensemble bmm compiled",
                                 timed(ens.train_block, n * ens_updates, args.seconds)))
            print(f"\n{net} nets, batch {batch}:")
            for name, rate in rows:
                print(f"  {name:32s} {rate:9.0f} /s   x{rate / lone:5.1f}")


if __name__ == "__main__":
    main()
