"""Control steps/s of evaluation and collection against raw MuJoCo, on all cores.

    python -m benchmarks.bench_sim_bound --domain walker2d
    python -m benchmarks.bench_sim_bound --domain hexapod --sims 16 --steps 200

Measured in one invocation, on the same compiled models, ``--sims`` simulations:

* ``raw``: ``mujoco.batch.Batch.step`` of the control step's substeps with fixed controls
  on all the process's CPUs: MuJoCo's physics and nothing else, the bound;
* ``raw 1 core``: a Python loop of ``mujoco.mj_step`` on one ``MjData`` (for scale);
* ``evaluation``: closed-loop episodes as :func:`~mmprl_rl.sim.evaluation.evaluate_actors`
  runs them: ``--sims`` random actors of the paper's networks, one batched forward pass
  and one simulator step a control step, an ended episode reset at once (so every
  simulation steps throughout), through the batched simulator and through the dm_control
  ``Environment``s one by one (``serial``, the path before the batched simulator);
* ``collection``: the agents' training simulations through TorchRL
  (:class:`~mmprl_rl.sim.envs.BatchedDomainEnv` ``step`` and partial ``reset``), random
  actions, batched and serial.

Printed: control steps/s of each and its ratio to ``raw``, and the resident memory one
batch of ``--sims`` simulations adds (its ``MjData`` per simulation). The target is evaluation at
>= 0.7 of raw (docs/results.md, "Speed").
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import mujoco.batch
import numpy as np
import torch
from tensordict import TensorDict

from domains.common import load_domain
from mmprl_rl.networks import build_actor, domain_network
from mmprl_rl.sim.batch import BatchSimulator, SerialSimulator, simulation_threads
from mmprl_rl.sim.envs import BatchedDomainEnv, make_dm_env
from mmprl_rl.sim.evaluation import StackedActor

TASK_KWARGS = {"walker2d": {}, "hexapod": {"terrain": "stairs"}}


def envs_of(domain: str, n: int) -> list:
    return [make_dm_env(domain, seed=i, **TASK_KWARGS[domain]) for i in range(n)]


def bench_raw(domain: str, n: int, steps: int) -> tuple[float, float]:
    """(all threads, one core) control steps/s of plain physics, fixed zero controls."""
    env = envs_of(domain, 1)[0]
    env.reset()
    model = env.physics.model.ptr
    sub = int(round(env.control_timestep() / env.physics.timestep()))
    batch = mujoco.batch.Batch(model, n, nthread=min(n, simulation_threads()))
    batch.reset()
    batch.step(nstep=sub)
    t0 = time.perf_counter()
    for _ in range(steps):
        batch.step(nstep=sub, stage=mujoco.mjtStage.mjSTAGE_VEL)
    all_cores = n * steps / (time.perf_counter() - t0)
    data = mujoco.MjData(model)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data, nstep=sub)
    return all_cores, steps / (time.perf_counter() - t0)


def batch_memory_mb(domain: str, n: int) -> float:
    """Resident memory (MB) a :class:`BatchSimulator` of ``n`` reset simulations adds."""
    def rss() -> float:
        with open("/proc/self/statm") as handle:
            return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    envs = envs_of(domain, n)
    for env in envs:
        env.reset()
    before = rss()
    sim = BatchSimulator(envs, load_domain(domain))
    sim.reset()
    sim.step(np.arange(n), np.zeros((n, envs[0].action_spec().shape[0])))
    return rss() - before


def bench_evaluation(domain: str, n: int, steps: int, *, batched: bool) -> float:
    """Closed-loop control steps/s of ``n`` random actors (ended episodes reset)."""
    module = load_domain(domain)
    torch.manual_seed(0)
    cfg = domain_network(domain)
    params = torch.stack([TensorDict.from_module(build_actor(cfg)).detach()
                          for _ in range(n)])
    policy = StackedActor(build_actor(cfg).module, params.get("module"))
    envs = envs_of(domain, n)
    sim = BatchSimulator(envs, module) if batched else SerialSimulator(envs)
    obs = np.stack([o["observation"] for o in sim.reset()])
    ids = np.arange(n)
    done = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        actions = policy(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        result = sim.step(ids, actions.astype(np.float64))
        obs = result.step.observation
        ended = np.flatnonzero(result.terminated | result.truncated | result.diverged)
        if len(ended):
            for i, o in zip(ended.tolist(), sim.reset(ended), strict=True):
                obs[i] = o["observation"]
        done += n
    return done / (time.perf_counter() - t0)


def bench_collection(domain: str, n: int, steps: int, *, batched: bool) -> float:
    """Control steps/s of TorchRL stepping of ``n`` training simulations."""
    env = BatchedDomainEnv(domain, n, seed=0, batched=batched, **TASK_KWARGS[domain])
    low, high = env.action_spec.space.low, env.action_spec.space.high
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        action = low + (high - low) * torch.rand(low.shape, generator=gen)
        out = env.step(td.set("action", action))["next"]
        td = out.clone()
        if out["done"].any():
            td = env.reset(td.set("_reset", out["done"].clone()))
    return n * steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domain", choices=sorted(TASK_KWARGS), default="walker2d",
                        help="robot (default walker2d)")
    parser.add_argument("--sims", type=int, default=32,
                        help="simulations stepped together (default 32)")
    parser.add_argument("--steps", type=int, default=300,
                        help="control steps timed per simulation (default 300)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    memory = batch_memory_mb(args.domain, args.sims)  # first: freed memory is not reused
    raw, raw_one = bench_raw(args.domain, args.sims, args.steps)
    rows = [("raw (all threads)", raw), ("raw 1 core", raw_one)]
    for kind, bench in (("evaluation", bench_evaluation), ("collection", bench_collection)):
        for batched in (True, False):
            rows.append((f"{kind} {'batched' if batched else 'serial'}",
                         bench(args.domain, args.sims, args.steps, batched=batched)))
    print(f"{args.domain}: {args.sims} simulations, {args.steps} control steps each, "
          f"{simulation_threads()} threads, torch 1 thread")
    for name, rate in rows:
        print(f"  {name:<22} {rate:>9.0f} control steps/s   {rate / raw:.2f} of raw")
    print(f"  one batch of {args.sims} simulations adds "
          f"{memory:.1f} MB of resident memory")


if __name__ == "__main__":
    main()
