"""Speed of the hexapod domain against raw MuJoCo on the same model, in the same run.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_hexapod.py               # domain vs mj_step
    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_hexapod.py --integrators # docs table
    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_hexapod.py --terrain     # boxes vs hfield
    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_hexapod.py --accessors   # cached structs
    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_hexapod.py --facts       # docs numbers
    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_hexapod.py --rewards     # reward readings

The domain's rate is full ``control.Environment.step`` calls (5 physics steps, 13 rays,
contacts, reward, termination) driven by the open-loop tripod gait; the raw rate is
``mujoco.mj_step`` on a fresh ``MjData`` of the same compiled model under the same gait,
reported per physics step and per control step (5 physics steps). Rates are from CPU
(process) time, best of ``--repeats``, the domain and raw loops timed alternately.
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
from dm_control.rl import control

from domains import hexapod
from domains.hexapod import model as hexapod_model
from domains.hexapod.gaits import tripod_gait


def _best(fn, repeats: int) -> float:
    """Best CPU time of ``repeats`` calls (process time: the machine is shared, and CPU time
    is what a job gets of a core; wall time mostly measures the scheduler under load)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def _best_pair(fn_a, fn_b, repeats: int) -> tuple[float, float]:
    """Best CPU times of two functions timed alternately, so both see the same load."""
    best_a = best_b = float("inf")
    for _ in range(repeats):
        best_a = min(best_a, _best(fn_a, 1))
        best_b = min(best_b, _best(fn_b, 1))
    return best_a, best_b


def domain_vs_raw(scenario: str, terrain: str | None, steps: int, repeats: int) -> None:
    """Prints control steps/s of the domain and of raw mj_step on the same model."""
    env = hexapod.load("walk", scenario=scenario, terrain=terrain, random=0)
    actions = [tripod_gait(k * hexapod.CONTROL_TIMESTEP, frequency=1.0) for k in range(steps)]

    def run_env() -> None:
        env.reset()
        for a in actions:
            if env.step(a).last():
                env.reset()

    env.reset()  # places this episode's terrain in the model the raw loop uses too
    m = env.physics.model.ptr
    d = mujoco.MjData(m)

    def run_raw() -> None:
        mujoco.mj_resetData(m, d)
        d.qpos[2] = hexapod_model.neutral_body_height()
        for a in actions:
            d.ctrl[:] = a
            mujoco.mj_step(m, d, hexapod.N_SUB_STEPS)

    t_env, t_raw = _best_pair(run_env, run_raw, repeats)
    env_rate = steps / t_env
    raw_rate = steps * hexapod.N_SUB_STEPS / t_raw
    raw_ctrl = raw_rate / hexapod.N_SUB_STEPS
    name = f"{scenario} {terrain or ''}"
    print(f"{name:15s} domain {env_rate:6.0f} control steps/s | raw mj_step {raw_rate:6.0f} "
          f"steps/s = {raw_ctrl:7.0f} control steps/s | ratio domain/raw {env_rate / raw_ctrl:.2f}")

    # Where a control step's time goes.
    env.reset()
    phys, tsk = env.physics, env.task
    parts = {"physics.step(5)": 0.0, "task methods": 0.0}
    for a in actions[: min(steps, 1000)]:
        t0 = time.process_time()
        tsk.before_step(a, phys)
        t1 = time.process_time()
        phys.step(hexapod.N_SUB_STEPS)
        t2 = time.process_time()
        tsk.after_step(phys)
        tsk.get_reward(phys)
        tsk.get_observation(phys)
        tsk.get_termination(phys)
        t3 = time.process_time()
        parts["physics.step(5)"] += t2 - t1
        parts["task methods"] += (t1 - t0) + (t3 - t2)
    n = min(steps, 1000)
    print("                per control step: " + ", ".join(
        f"{k} {v / n * 1e6:.0f} us" for k, v in parts.items()))


def integrators(repeats: int) -> None:
    """Stability and speed of each integrator, with and without armature (docs table)."""
    reference: dict[float, np.ndarray] = {}
    for integrator in ("implicitfast", "implicit", "Euler", "RK4"):
        for armature in (hexapod_model.JOINT_ARMATURE, 0.0):
            root = hexapod_model.build_model()
            root.option.integrator = integrator
            root.default.joint.armature = armature
            m = mujoco.MjModel.from_xml_string(root.to_xml_string())
            d = mujoco.MjData(m)
            rng = np.random.default_rng(0)
            stats = {"warnings": 0, "qdot": 0.0}

            def random_targets(m=m, d=d, rng=rng, stats=stats) -> None:
                for _ in range(2):
                    mujoco.mj_resetData(m, d)
                    d.qpos[2] = hexapod_model.neutral_body_height()
                    for _ in range(500):
                        d.ctrl[:] = rng.uniform(-0.785, 0.785, 18)
                        mujoco.mj_step(m, d, hexapod.N_SUB_STEPS)
                        stats["qdot"] = max(stats["qdot"], float(np.abs(d.qvel[6:]).max()))
                    stats["warnings"] += int(sum(w.number for w in d.warning))

            rate = 2 * 500 * hexapod.N_SUB_STEPS / _best(random_targets, repeats)
            mujoco.mj_resetData(m, d)
            d.qpos[2] = hexapod_model.neutral_body_height()
            for k in range(hexapod.EPISODE_STEPS):
                d.ctrl[:] = tripod_gait(k * hexapod.CONTROL_TIMESTEP, frequency=1.0)
                mujoco.mj_step(m, d, hexapod.N_SUB_STEPS)
            gait_warn = int(sum(w.number for w in d.warning))
            final = reference.setdefault(armature, d.qpos.copy())
            print(f"{integrator:12s} armature {armature:5.3f}: random targets {rate:7.0f} "
                  f"steps/s, warnings {stats['warnings']}, max |qdot| {stats['qdot']:.3g} "
                  f"rad/s | tripod 1 Hz, 50 s: x {d.qpos[0]:6.2f} m, z {d.qpos[2]:.3f} m, "
                  f"warnings {gait_warn}, max |qpos - implicitfast's| "
                  f"{np.abs(d.qpos - final).max():.3g}")


def terrain(repeats: int) -> None:
    """Physics steps/s on the floor plane, plane + the training's boxes, and a 2 cm hfield."""
    variants = {}
    variants["plane"] = hexapod_model.model_xml()
    variants["plane + 22 boxes"] = hexapod.get_model_and_assets("N", "stairs")[0]
    for name, (ncol, nrow) in {"hfield 2 cm x 5 cm": (2501, 321),
                               "hfield 1 cm x 5 cm": (5001, 321)}.items():
        root = hexapod_model.build_model()
        root.asset.add("hfield", name="ground", nrow=nrow, ncol=ncol, size=(25, 8, 4, 0.1))
        floor = root.find("geom", "floor")
        floor.size = None
        floor.type = "hfield"
        floor.hfield = "ground"
        floor.pos = (20, 0, -2)
        variants[name] = root.to_xml_string()
    for name, xml in variants.items():
        m = mujoco.MjModel.from_xml_string(xml)
        if m.nhfield:
            m.hfield_data[:] = 0.5  # flat ground at z = 0
        if name.startswith("plane +"):
            physics = hexapod.Physics.from_xml_string(xml)
            task = hexapod.Walk(terrain="stairs", random=0)
            task.initialize_episode(physics)
            m = physics.model.ptr
        d = mujoco.MjData(m)
        rng = np.random.default_rng(0)
        ncon = []

        def run(m=m, d=d, rng=rng, ncon=ncon) -> None:
            mujoco.mj_resetData(m, d)
            d.qpos[2] = hexapod_model.neutral_body_height()
            for k in range(4000):
                if k % 5 == 0:
                    d.ctrl[:] = rng.uniform(-0.3, 0.3, 18)
                mujoco.mj_step(m, d)
                ncon.append(d.ncon)

        rate = 4000 / _best(run, repeats)
        print(f"{name:20s} {rate:8.0f} physics steps/s, mean contacts {np.mean(ncon):.1f}")


class _UncachedPhysics(hexapod.Physics):
    """The domain's Physics, but its measurements fetch dm_control's ``physics.model.ptr``
    and ``physics.data.ptr`` on every access instead of once per compiled model."""

    @property
    def _m(self) -> mujoco.MjModel:
        return self.model.ptr

    @_m.setter
    def _m(self, _: mujoco.MjModel) -> None:
        pass

    @property
    def _d(self) -> mujoco.MjData:
        return self.data.ptr

    @_d.setter
    def _d(self, _: mujoco.MjData) -> None:
        pass


def accessors(steps: int, repeats: int) -> None:
    """Cost of a control step with the raw structs cached in Physics against fetched from
    dm_control on every access: the full ``Environment.step`` and the task's part of it
    (everything but ``physics.step``). Each of ``repeats`` rounds times both variants on
    ``steps`` control steps, one after the other; the per-round differences are paired, so
    their median is robust to the load of a shared machine."""
    xml, _ = hexapod.get_model_and_assets("N")
    actions = [tripod_gait(k * hexapod.CONTROL_TIMESTEP, frequency=1.0) for k in range(steps)]
    envs = []
    for physics_class in (hexapod.Physics, _UncachedPhysics):
        task = hexapod.Walk(scenario="N", random=0)
        envs.append(control.Environment(
            physics_class.from_xml_string(xml), task, n_sub_steps=hexapod.N_SUB_STEPS,
            time_limit=hexapod.EPISODE_STEPS * hexapod.CONTROL_TIMESTEP))
    rewards = []
    for env in envs:  # both give the same episode
        env.reset()
        rewards.append([env.step(a).reward for a in actions[:200]])
    assert rewards[0] == rewards[1]

    def full(env) -> None:
        env.reset()
        for a in actions:
            if env.step(a).last():
                env.reset()

    def task_part(env) -> None:
        physics, task = env.physics, env.task
        env.reset()
        for a in actions:
            task.before_step(a, physics)
            task.after_step(physics)
            task.get_reward(physics)
            task.get_observation(physics)
            task.get_termination(physics)

    for label, run in (("Environment.step", full), ("task methods", task_part)):
        cached, fetched = [], []
        for _ in range(repeats):
            cached.append(_best(lambda run=run: run(envs[0]), 1) / steps * 1e6)
            fetched.append(_best(lambda run=run: run(envs[1]), 1) / steps * 1e6)
        diff = float(np.median(np.subtract(fetched, cached)))
        print(f"walk N, {label:16s}: best {min(cached):6.1f} us a control step with the "
              f"structs cached, {min(fetched):6.1f} us fetched per access; median paired "
              f"difference {diff:+.2f} us ({diff / float(np.median(cached)):+.1%})")


def facts() -> None:
    """The model's measured numbers quoted in docs/hexapod.md."""
    env = hexapod.load("walk", scenario="N", random=0)
    m = env.physics.model
    print(f"total mass {m.body_subtreemass[1]:.4f} kg, body {m.body_mass[1]:.3f} kg, "
          f"body inertia {np.round(m.body_inertia[1], 5)} kg m^2")
    env.reset()
    heights, rewards = [], []
    for _ in range(hexapod.EPISODE_STEPS):
        ts = env.step(np.zeros(18))
        heights.append(ts.observation["observation"][0])
        rewards.append(ts.reward)
    terms = env.task.reward_terms(env.physics)
    print(f"neutral pose: body height {np.mean(heights[100:]):.4f} m (geometry "
          f"{hexapod_model.neutral_body_height():.4f} m), joint angles "
          f"{np.round(env.physics.joint_angles()[:3], 4)} (leg 0), "
          f"reward/step {np.mean(rewards[100:]):.4f}, ||tau||^2 {terms['tau_sq']:.2f} "
          f"(w1 term {hexapod.REWARD_WEIGHTS[1] * terms['tau_sq']:.4f}), "
          f"wrench norms leg 0 {np.round(env.physics.joint_wrench_norms()[:3], 3)} N, "
          f"servo torques leg 0 {np.round(env.physics.data.actuator_force[:3], 3)} N m")
    w1 = hexapod.REWARD_WEIGHTS[1]
    per_joint_sq = np.sum(env.physics.joint_wrenches() ** 2, axis=1)
    print(f"if tau_j were |F|^2 + |T|^2 (then squared again): w1 ||tau||^2 = "
          f"{w1 * np.sum(per_joint_sq ** 2):.3f} per standing step")
    env.reset()
    norm_terms, quartic_terms = [], []
    for k in range(hexapod.EPISODE_STEPS):
        env.step(tripod_gait(k * hexapod.CONTROL_TIMESTEP, frequency=1.0))
        per_joint_sq = np.sum(env.physics.joint_wrenches() ** 2, axis=1)
        norm_terms.append(w1 * per_joint_sq.sum())
        quartic_terms.append(w1 * np.sum(per_joint_sq ** 2))
    print(f"1 Hz tripod gait, w1 ||tau||^2 per step: as implemented mean "
          f"{np.mean(norm_terms):.3f} max {np.max(norm_terms):.3f}; quartic reading mean "
          f"{np.mean(quartic_terms):.3f} max {np.max(quartic_terms):.3f}")
    for frequency in GAIT_FREQUENCIES:
        env.reset()
        x0 = env.physics.body_position()[0]
        beh, heights, rewards = [], [], []
        for k in range(hexapod.EPISODE_STEPS):
            ts = env.step(tripod_gait(k * hexapod.CONTROL_TIMESTEP, frequency=frequency))
            rewards.append(ts.reward)
            beh.append(ts.observation["behavior"])
            heights.append(ts.observation["observation"][0])
            if ts.last():
                break
        distance = ts.observation["x_position"][0] - x0
        y = env.physics.body_position()[1]
        print(f"tripod gait {frequency} Hz: {k + 1} steps, x {distance:.2f} m, y {y:.2f} m, "
              f"stance "
              f"{np.round(hexapod.raw_descriptor(np.array(beh)), 2)}, "
              f"terminated {ts.discount == 0}, mean reward {np.mean(rewards):.4f}")
    for scenario in ("T3", "T25"):
        env = hexapod.load("walk", scenario=scenario, random=0)
        env.reset()
        for _ in range(100):
            ts = env.step(np.zeros(18))
        p = env.physics
        foot_z = [p.named.data.site_xpos[f"foot_{k}"][2] for k in range(6)]
        stubs = [k for k in range(6) if p.named.model.geom_size[f"tibia_{k}"][1] < 0.01]
        print(f"{scenario}, neutral targets, 5 s: foot heights {np.round(foot_z, 3)} m, "
              f"contacts {ts.observation['behavior']}, body height "
              f"{ts.observation['observation'][0]:.3f} m, tilt "
              f"{np.degrees(np.arccos(p.upright())):.1f} deg, toe stub mass "
              f"{1000 * p.named.model.body_mass[f'tibia_{stubs[0]}']:.2f} g, "
              f"terminated {ts.discount == 0}")
    rng = np.random.default_rng(0)
    for terrain in ("flat", "stairs"):
        env = hexapod.load("walk", terrain=terrain, random=1)
        top, ends, steps, warnings = 0.0, 0, 0, 0
        for _ in range(10):
            env.reset()
            for _ in range(hexapod.EPISODE_STEPS):
                ts = env.step(rng.uniform(-0.785, 0.785, 18))
                steps += 1
                top = max(top, env.physics.body_height())
                if ts.last():
                    break
            ends += ts.discount == 0
            warnings += int(sum(w.number for w in env.physics.data.warning))
        print(f"uniform random targets, {terrain}: 10 episodes, {steps} steps, {ends} ended by "
              f"a fall, highest body {top:.3f} m, MuJoCo warnings {warnings}")


GAIT_FREQUENCIES = (1.0, 1.5, 2.0, 2.5)
"""The tripod gaits of ``--facts`` and ``--rewards`` (Hz)."""

ADVANCE_WINDOW = 20  # control steps (1 s)
ADVANCE_MIN = 0.05  # m: a step "advances" when the body is this far ahead 1 s later


def reading_rewards(terrain: str, episodes: int, seed: int = 0) -> dict[str, dict]:
    """Per-step reward of every reading for standing still and each scripted tripod gait.

    Each behaviour runs ``episodes`` episodes of one env seeded ``seed`` (so every
    behaviour meets the same terrains and initial noise); every step evaluates the reward
    terms of every reading of ``hexapod.REWARD_READINGS`` on the same state, so the
    readings are compared on identical rollouts. A step *advances* when the body's x
    ``ADVANCE_WINDOW`` steps later (or at the episode's end) is at least ``ADVANCE_MIN``
    ahead: an open-loop gait stalls against a step it cannot climb.

    Returns:
        Behaviour label -> ``{"reward": {reading: mean reward per step}, "return":
        {reading: mean episode return}, "advancing": {reading: mean reward per advancing
        step}, "advancing_share": share of advancing steps, "steps": mean steps an
        episode, "falls": episodes ended by a fall, "distance": mean forward distance (m)}``.
    """
    behaviours = {"stand": None, **{f"tripod {f:g} Hz": f for f in GAIT_FREQUENCIES}}
    names = list(hexapod.REWARD_READINGS)
    out = {}
    for label, frequency in behaviours.items():
        env = hexapod.load("walk", terrain=terrain, random=seed)
        task, physics = env.task, env.physics
        rows, advancing = [], []
        falls = 0
        distance = 0.0
        for _ in range(episodes):
            env.reset()
            xs = []
            for k in range(hexapod.EPISODE_STEPS):
                action = (np.zeros(18) if frequency is None
                          else tripod_gait(k * hexapod.CONTROL_TIMESTEP, frequency=frequency))
                ts = env.step(action)
                rows.append([task.combine(task.reward_terms(physics, reading=n))
                             for n in names])
                xs.append(ts.observation["x_position"][0])
                if ts.last():
                    break
            xs = np.array(xs)
            ahead = xs[np.minimum(np.arange(len(xs)) + ADVANCE_WINDOW, len(xs) - 1)]
            advancing.extend((ahead - xs >= ADVANCE_MIN).tolist())
            falls += int(ts.discount == 0)
            distance += xs[-1]
        rows, advancing = np.array(rows), np.array(advancing)
        moving = rows[advancing].mean(axis=0) if advancing.any() else np.full(len(names),
                                                                               np.nan)
        out[label] = {"reward": dict(zip(names, rows.mean(axis=0), strict=True)),
                      "return": dict(zip(names, rows.sum(axis=0) / episodes, strict=True)),
                      "advancing": dict(zip(names, moving, strict=True)),
                      "advancing_share": float(advancing.mean()),
                      "steps": len(rows) / episodes, "falls": falls,
                      "distance": distance / episodes}
    return out


def _reading_table(res: dict[str, dict], key: str) -> None:
    labels = list(res)
    print("| reading | " + " | ".join(labels) + " | best gait - stand |")
    print("| --- |" + " --- |" * (len(labels) + 1))
    for name in hexapod.REWARD_READINGS:
        cells = [f"{res[b][key][name]:.4f}" for b in labels]
        if key == "reward":
            cells = [f"{c} ({res[b]['return'][name]:.0f})" for c, b in zip(cells, labels,
                                                                             strict=True)]
        margin = max(res[b][key][name] for b in labels[1:]) - res["stand"][key][name]
        print(f"| {name} | " + " | ".join(cells) + f" | {margin:+.4f} |")


def rewards(episodes: int) -> None:
    """Markdown tables of the reward readings (docs/hexapod.md, "Reward readings")."""
    for terrain_kind in ("flat", hexapod.TRAINING_TERRAIN):
        res = reading_rewards(terrain_kind, episodes)
        print(f"\n{terrain_kind}, {episodes} episodes a behaviour: mean reward per step "
              f"(mean episode return)\n")
        _reading_table(res, "reward")
        print("| distance, steps, falls | " + " | ".join(
            f"{r['distance']:.2f} m, {r['steps']:.0f}, {r['falls']}" for r in res.values())
            + " | |")
        if terrain_kind != "flat":
            print(f"\n{terrain_kind}: mean reward per advancing step (stand: all steps)\n")
            _reading_table({b: r if b != "stand" else {**r, "advancing": r["reward"]}
                            for b, r in res.items()}, "advancing")
            print("| share of steps advancing | " + " | ".join(
                f"{r['advancing_share']:.2f}" for r in res.values()) + " | |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="control steps per timing")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--integrators", action="store_true")
    parser.add_argument("--terrain", action="store_true")
    parser.add_argument("--accessors", action="store_true")
    parser.add_argument("--facts", action="store_true")
    parser.add_argument("--rewards", action="store_true")
    parser.add_argument("--episodes", type=int, default=5, help="episodes a behaviour "
                        "(--rewards)")
    args = parser.parse_args()
    if args.facts:
        facts()
    elif args.rewards:
        rewards(args.episodes)
    elif args.integrators:
        integrators(args.repeats)
    elif args.terrain:
        terrain(args.repeats)
    elif args.accessors:
        accessors(args.steps, args.repeats)
    else:
        for scenario, terrain_kind in (("N", None), ("N", "stairs"), ("S10", None)):
            domain_vs_raw(scenario, terrain_kind, args.steps, args.repeats)


if __name__ == "__main__":
    main()
