"""DDPG update throughput for n agents: separate TorchRL agents vs the batched learner.

Map creation (paper Sec. III-C) runs 8 DDPG agents side by side. This measures agent-updates
per second (one agent's one gradient update = 1) for:

* ``lone``: ONE ``DDPGAgent`` block (``tests/reference_ddpg.py``: TorchRL DDPGLoss + fused
  Adam + SoftUpdate), the straightforward one-agent-at-a-time loop, the baseline of the
  ratios;
* ``(a) 8 x DDPGAgent``: ``train_block`` of n separate reference agents, one after the other;
* ``(b) ensemble bmm``: :class:`~mmprl_rl.agents.DDPGEnsemble` (stacked parameters, one
  ``baddbmm`` per layer, per-agent fused Adam), the project's learner;
* ``(b') ensemble vmap``: the same ensemble with ``torch.vmap(functional_call)`` over the
  real modules instead of ``baddbmm``;
* ``(c) ensemble bmm compiled``: the ensemble with ``torch.compile`` of its per-update loss
  (``--compile``; the first call compiles for tens of seconds, not counted).

``--algorithm ddpg td3`` gives row (b) once per algorithm (``DDPGConfig.algorithm``; TD3
with its defaults, ``target_update="update"`` for both), to compare the cost of a TD3
update with a DDPG one; the other rows are DDPG.

It also reports whether TorchRL's DDPGLoss runs over ``tensordict.nn.EnsembleModule``.

``--adam`` instead compares the ensemble's Adam steps on the same work (agent-updates/s,
best of ``--repeats`` alternating runs): the library's per-agent step (the private
``torch._fused_adam_`` kernel on per-agent views), the same per-agent arithmetic through
the public ``Adam.step()`` over per-agent views, and the public ``Adam.step()`` over the
stacked tensors (``fused=True``, the library's fallback, and ``foreach=True``), which is not
size-independent (see :mod:`mmprl_rl.agents.per_agent_adam`).

``--learning SECONDS`` instead compares DDPG settings by learning speed: one reference
``DDPGAgent`` per setting trains on the Walker2D domain through ``train_ddpg`` for SECONDS
of this process's CPU time, and the table gives, at each minute, the env steps reached and
the mean return of the last 10 training episodes (how the ``fast`` preset was chosen,
docs/agents.md).

Usage::

    .venv/bin/python -m benchmarks.bench_ddpg_update [--agents 8] [--nets walker2d hexapod]
        [--batch 1 256] [--seconds 2] [--compile] [--clock cpu|wall] [--algorithm ddpg td3]
    .venv/bin/python -m benchmarks.bench_ddpg_update --adam [--repeats 3] [--nets ...]
    .venv/bin/python -m benchmarks.bench_ddpg_update --learning 360 [--settings paper fast]
"""

from __future__ import annotations

import argparse
import os
import time

import torch
from tensordict import TensorDict
from torch.func import functional_call, vmap

from mmprl_rl.agents import DDPGConfig, DDPGEnsemble
from mmprl_rl.agents.batched import ddpg_losses, to_module_layout
from mmprl_rl.networks import ActorNet, CriticNet, NetworkConfig, domain_network
from tests.reference_ddpg import DDPGAgent, train_ddpg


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


CLOCK = {"cpu": time.process_time, "wall": time.perf_counter}
clock = time.process_time


def timed(fn, updates_per_call: int, seconds: float) -> float:
    """Calls ``fn`` once to warm up, then until ``seconds`` pass; returns updates/s."""
    fn()
    calls, start = 0, clock()
    while True:
        fn()
        calls += 1
        elapsed = clock() - start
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


def use_stacked_adam(ens: DDPGEnsemble, **adam_options) -> DDPGEnsemble:
    """Swaps the per-agent Adam for one public Adam over the stacked tensors."""
    optimizer = torch.optim.Adam([
        {"params": ens._actor_trainable, "lr": ens.config.lr_actor},
        {"params": ens._critic_trainable, "lr": ens.config.lr_critic}], **adam_options)

    def step(loss: torch.Tensor) -> None:
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    ens._adam_step = step
    return ens


def use_public_per_agent_adam(ens: DDPGEnsemble) -> DDPGEnsemble:
    """Swaps the kernel step for a public ``Adam(fused=True)`` over per-agent views.

    The same per-agent arithmetic (so the same size-independence) through public API:
    every agent's view of every tensor is a parameter of its own, with its own state.
    """
    optimizer = torch.optim.Adam([
        {"params": [v for p in params for v in p.detach().unbind(0)], "lr": lr}
        for params, lr in ((ens._actor_trainable, ens.config.lr_actor),
                           (ens._critic_trainable, ens.config.lr_critic))], fused=True)
    views = [v for group in optimizer.param_groups for v in group["params"]]

    def step(grads) -> None:
        for view, grad in zip(views, (v for g in grads for v in g.unbind(0)), strict=True):
            view.grad = grad
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    ens.adam.step = step
    return ens


ADAM_VARIANTS = {
    "per-agent views, private kernel (the library)": lambda ens: ens,
    "per-agent views, public Adam.step()": use_public_per_agent_adam,
    "stacked, public Adam(fused=True) (fallback)":
        lambda ens: setattr(ens.adam, "use_kernel", False) or ens,
    "stacked, public Adam(foreach=True)": lambda ens: use_stacked_adam(ens, foreach=True),
}
"""The Adam steps ``--adam`` compares (each maps a fresh ensemble to the variant)."""


def compare_adam(args: argparse.Namespace) -> None:
    n = args.agents
    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.clock} clock, n = {n} "
          f"agents; ensemble agent-updates/s, best of {args.repeats} alternating runs of "
          f"{args.seconds:g} s")
    for net in args.nets:
        nc = domain_network(net)
        for batch in args.batch:
            # ensemble updates/s (of all n agents together), roughly, to size the blocks
            guess = {(1, "walker2d"): 700, (256, "walker2d"): 100, (1, "hexapod"): 100,
                     (256, "hexapod"): 6}.get((batch, net), 50) * 8 / n
            cfg = DDPGConfig(batch_size=batch, buffer_size=4000,
                             updates_per_block=updates_for(args.seconds, guess))
            best = dict.fromkeys(ADAM_VARIANTS, 0.0)
            for _ in range(args.repeats):
                for name, variant in ADAM_VARIANTS.items():
                    ens = variant(DDPGEnsemble(cfg, nc, n, seed=0))
                    ens.observe(torch.stack([fake_stream(nc, 2000, i) for i in range(n)]))
                    rate = timed(ens.train_block, n * cfg.updates_per_block, args.seconds)
                    best[name] = max(best[name], rate)
            print(f"\n{net} nets, batch {batch}:")
            base = best[next(iter(ADAM_VARIANTS))]
            for name, rate in best.items():
                print(f"  {name:46s} {rate:9.0f} /s   x{rate / base:5.2f}")
    print(f"\nload average (1 min) at the end: {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} CPUs")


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


LEARNING_SETTINGS: dict[str, DDPGConfig] = {
    "paper": DDPGConfig(buffer_size=1_000_000),
    "fast": DDPGConfig(lr_actor=1e-3, lr_critic=1e-3, tau=0.005, batch_size=256,
                       updates_per_block=250, target_update="update", warmup_steps=1000,
                       buffer_size=1_000_000),
    "b256_u100_lr1e-3": DDPGConfig(lr_actor=1e-3, lr_critic=1e-3, tau=0.005, batch_size=256,
                                   updates_per_block=100, target_update="update",
                                   warmup_steps=1000, buffer_size=1_000_000),
    "b64_u500_lr3e-4": DDPGConfig(lr_actor=3e-4, lr_critic=3e-4, tau=0.005, batch_size=64,
                                  updates_per_block=500, target_update="update",
                                  warmup_steps=1000, buffer_size=1_000_000),
}
"""Settings compared by ``--learning`` (``paper`` and ``fast`` as the presets, with a 1e6
buffer, which a run of this length never fills)."""


def learning_curve(name: str, budget: float, seed: int) -> str:
    from mmprl_rl.sim.envs import make_env

    agent = DDPGAgent(LEARNING_SETTINGS[name], domain_network("walker2d"), seed=seed)
    start = time.process_time()
    marks: list[tuple[float, int]] = []

    def callback(agent: DDPGAgent, result) -> bool:
        marks.append((time.process_time() - start, result.frames))
        return marks[-1][0] > budget

    result = train_ddpg(lambda: make_env("walker2d", seed=seed), agent,
                        total_frames=10**9, frames_per_batch=1000, callback=callback)
    cells = []
    for minute in range(60, int(budget) + 1, 60):
        frames = max([f for t, f in marks if t <= minute] or [0])
        window = [r for r, end in zip(result.episode_returns, result.episode_end_steps,
                                      strict=True) if end <= frames][-10:]
        mean = sum(window) / len(window) if window else float("nan")
        cells.append(f"{frames // 1000:4d}k {mean:5.0f}")
    return f"  {name:18s} " + " | ".join(cells)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--agents", type=int, default=8)
    parser.add_argument("--nets", nargs="+", default=["walker2d", "hexapod"],
                        choices=["walker2d", "hexapod"])
    parser.add_argument("--batch", nargs="+", type=int, default=[1, 256])
    parser.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    parser.add_argument("--compile", action="store_true", help="also measure (c)")
    parser.add_argument("--algorithm", nargs="+", default=["ddpg"], choices=["ddpg", "td3"],
                        help="row (b) once per algorithm")
    parser.add_argument("--adam", action="store_true",
                        help="compare the ensemble's Adam steps instead")
    parser.add_argument("--repeats", type=int, default=3, help="runs per --adam variant")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--learning", type=float, default=None, metavar="SECONDS",
                        help="compare settings by Walker2D learning for SECONDS CPU each")
    parser.add_argument("--settings", nargs="+", default=list(LEARNING_SETTINGS),
                        choices=sorted(LEARNING_SETTINGS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--clock", choices=sorted(CLOCK), default="cpu",
                        help="cpu: this process's CPU time (robust on a shared machine, "
                             "with 1 thread); wall: elapsed time")
    args = parser.parse_args()
    global clock
    clock = CLOCK[args.clock]
    if args.learning is not None:
        torch.set_num_threads(args.threads)
        minutes = " | ".join(f"{m // 60:2d} min: steps return"
                             for m in range(60, int(args.learning) + 1, 60))
        print(f"Walker2D, seed {args.seed}, CPU time of this process; at {minutes}")
        for name in args.settings:
            print(learning_curve(name, args.learning, args.seed), flush=True)
        return
    torch.set_num_threads(args.threads)
    if args.adam:
        compare_adam(args)
        return
    n = args.agents
    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.clock} clock, n = {n} "
          "agents; agent-updates/s (ratio vs the lone TorchRL agent)")
    print("TorchRL DDPGLoss over EnsembleModule:",
          torchrl_ensemble_check(domain_network("walker2d"), n))
    for net in args.nets:
        nc = domain_network(net)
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
            for algorithm in args.algorithm:
                acfg = (ecfg if args.algorithm == ["ddpg"] else
                        ecfg.replace(algorithm=algorithm, target_update="update"))
                ens = DDPGEnsemble(acfg, nc, n, seed=0)
                ens.observe(torch.stack([fake_stream(nc, 2000, i) for i in range(n)]))
                label = "" if args.algorithm == ["ddpg"] else f" {algorithm}"
                rows.append((f"(b) ensemble bmm{label}",
                             timed(ens.train_block, n * ens_updates, args.seconds)))
            ens_v = use_vmap(DDPGEnsemble(ecfg, nc, n, seed=0), nc)
            ens_v.observe(torch.stack([fake_stream(nc, 2000, i) for i in range(n)]))
            rows.append(("(b') ensemble vmap", timed(ens_v.train_block, n * ens_updates,
                                                     args.seconds)))
            if args.compile:
                with compiled_losses():
                    start = time.perf_counter()
                    ens.train_block()
                    print(f"  (compiling {net}, batch {batch}: "
                          f"{time.perf_counter() - start:.0f} s wall)")
                    rows.append(("(c) ensemble bmm compiled",
                                 timed(ens.train_block, n * ens_updates, args.seconds)))
            print(f"\n{net} nets, batch {batch}:")
            for name, rate in rows:
                print(f"  {name:32s} {rate:9.0f} /s   x{rate / lone:5.1f}")
    print(f"\nload average (1 min) at the end: {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
