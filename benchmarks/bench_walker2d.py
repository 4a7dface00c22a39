"""Walker2D domain speed: control steps/s of the domain vs raw ``mujoco.mj_step``.

Three ways to advance one control step (4 physics steps of 0.002 s) of the same compiled
model, random actions, reset on a fall:

* ``raw``: ``data.ctrl[:] = a; mujoco.mj_step(model, data, nstep=4)`` (the floor);
* ``task``: the task's methods alone, ``before_step / physics.step / after_step /
  get_reward / get_termination / get_observation``;
* ``env``: ``dm_control.rl.control.Environment.step`` (what TorchRL's wrapper calls).

Usage::

    .venv/bin/python benchmarks/bench_walker2d.py [--steps 20000] [--scenario N]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from domains.walker2d import N_SUB_STEPS, load


def bench_raw(env, actions: np.ndarray) -> float:
    model, data = env.physics.model.ptr, env.physics.data.ptr
    mujoco.mj_resetData(model, data)
    t0 = time.perf_counter()
    for a in actions:
        data.ctrl[:] = a
        mujoco.mj_step(model, data, nstep=N_SUB_STEPS)
        if not (0.8 < data.qpos[1] < 2.0 and -1.0 < data.qpos[2] < 1.0):
            mujoco.mj_resetData(model, data)
    return len(actions) / (time.perf_counter() - t0)


def bench_task(env, actions: np.ndarray) -> float:
    task, physics = env.task, env.physics
    env.reset()
    t0 = time.perf_counter()
    for a in actions:
        task.before_step(a, physics)
        physics.step(N_SUB_STEPS)
        task.after_step(physics)
        task.get_reward(physics)
        done = task.get_termination(physics)
        task.get_observation(physics)
        if done is not None:
            env.reset()
    return len(actions) / (time.perf_counter() - t0)


def bench_env(env, actions: np.ndarray) -> float:
    env.reset()
    t0 = time.perf_counter()
    for a in actions:
        if env.step(a).last():
            env.reset()
    return len(actions) / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--scenario", default="N")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs")
    args = parser.parse_args(argv)
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:
        pass
    env = load(scenario=args.scenario, random=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (args.steps, 6))
    rates = {name: max(fn(env, actions) for _ in range(args.repeats))
             for name, fn in (("raw", bench_raw), ("task", bench_task), ("env", bench_env))}
    print(f"walker2d {args.scenario}, {args.steps} control steps, best of {args.repeats}, "
          f"1 thread (control steps/s):")
    for name, rate in rates.items():
        print(f"  {name:5s} {rate:9.0f} /s   ratio to raw mj_step {rate / rates['raw']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
