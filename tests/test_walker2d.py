"""Walker2D domain: Walker2d-v5 physics, scenarios, descriptor (paper III-A-2, IV-B-2)."""

from __future__ import annotations

import functools
import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from domains.common.scenarios import MjcfEdit, Scenario  # noqa: E402
from domains.walker2d import (  # noqa: E402
    ACTUATORS,
    DESCRIPTOR_SPACE,
    DESCRIPTOR_SPACE_V1,
    EPISODE_STEPS,
    N_SUB_STEPS,
    SCENARIOS,
    UnknownScenarioError,
    get_model_and_assets,
    load,
    raw_descriptor,
)

GEAR = 100.0


def _set_state(env, qpos, qvel):
    """Resets env (episode counters) and puts the physics in the given state."""
    env.reset()
    with env.physics.reset_context():
        env.physics.data.qpos[:] = qpos
        env.physics.data.qvel[:] = qvel


def _task_step(env, action):
    """One control step through the task methods, in ``control.Environment``'s order."""
    task, physics = env.task, env.physics
    task.before_step(action, physics)
    physics.step(N_SUB_STEPS)
    task.after_step(physics)
    return (task.get_reward(physics), task.get_termination(physics),
            task.get_observation(physics))


def _rollout(env, actions):
    ts = env.reset()
    obs = [ts.observation["observation"]]
    rewards = []
    for a in actions:
        ts = env.step(a)
        obs.append(ts.observation["observation"])
        rewards.append(ts.reward)
        if ts.last():
            break
    return np.stack(obs), np.array(rewards)


# --- against Gymnasium's Walker2d-v5 ----------------------------------------------------
@pytest.fixture(scope="module")
def gym_walker():
    gym = pytest.importorskip("gymnasium", reason="gymnasium[mujoco] is a dev dependency")
    env = gym.make("Walker2d-v5").unwrapped
    env.reset(seed=0)
    yield env
    env.close()


def test_compiled_model_equals_walker2d_v5(gym_walker):
    ours = load(random=0).physics.model.ptr
    theirs = gym_walker.model
    for field in ("body_mass", "body_inertia", "body_pos", "body_ipos", "geom_size",
                  "geom_pos", "geom_quat", "geom_friction", "geom_contype", "geom_conaffinity",
                  "geom_condim", "jnt_range", "jnt_pos", "jnt_axis", "dof_damping",
                  "dof_armature", "actuator_gear", "actuator_ctrlrange", "qpos0"):
        np.testing.assert_array_equal(getattr(ours, field), getattr(theirs, field),
                                      err_msg=field)
    assert ours.opt.timestep == theirs.opt.timestep == 0.002
    assert ours.opt.integrator == theirs.opt.integrator
    np.testing.assert_array_equal(ours.opt.gravity, theirs.opt.gravity)
    assert gym_walker.frame_skip == N_SUB_STEPS
    # torso capsule from z 1.05 to 1.45, both feet friction 1.9
    torso = ours.geom("torso_geom")
    assert torso.size[0] == pytest.approx(0.05)
    assert ours.body("torso").pos[2] + np.array([-1, 1]) * torso.size[1] == pytest.approx(
        [1.05, 1.45])
    assert ours.geom("foot_geom").friction[0] == ours.geom("foot_left_geom").friction[0] == 1.9


def test_same_state_and_actions_give_gymnasium_trajectory(gym_walker):
    rng = np.random.default_rng(1)
    qpos = gym_walker.init_qpos + rng.uniform(-0.005, 0.005, 9)
    qvel = rng.uniform(-0.005, 0.005, 9)
    actions = rng.uniform(-1, 1, (200, 6))
    env = load(random=0)
    gym_walker.set_state(qpos, qvel)
    _set_state(env, qpos, qvel)
    np.testing.assert_allclose(env.task.get_observation(env.physics)["observation"],
                               gym_walker._get_obs(), rtol=0, atol=1e-12)
    fell = None
    for t, a in enumerate(actions):
        g_obs, g_rew, g_term, _, g_info = gym_walker.step(a)
        reward, discount, obs = _task_step(env, a)
        np.testing.assert_allclose(obs["observation"], g_obs, rtol=0, atol=1e-9,
                                   err_msg=f"step {t}")
        assert reward == pytest.approx(g_rew, abs=1e-9), t
        assert obs["x_position"][0] == pytest.approx(g_info["x_position"], abs=1e-12)
        assert (discount == 0.0) == g_term, t
        if g_term and fell is None:
            fell = t
    # random torques make it fall; the comparison above ran on through the fall
    assert fell is not None and fell < 150


def test_environment_step_terminates_like_gymnasium(gym_walker):
    rng = np.random.default_rng(2)
    qpos = gym_walker.init_qpos + rng.uniform(-0.005, 0.005, 9)
    qvel = rng.uniform(-0.005, 0.005, 9)
    env = load(random=0)
    gym_walker.set_state(qpos, qvel)
    _set_state(env, qpos, qvel)
    for t in range(EPISODE_STEPS):
        a = rng.uniform(-1, 1, 6)
        _, g_rew, g_term, _, _ = gym_walker.step(a)
        ts = env.step(a)
        assert ts.reward == pytest.approx(g_rew, abs=1e-9)
        assert ts.last() == g_term, t
        if g_term:
            assert ts.discount == 0.0  # TorchRL's DMControlWrapper: terminated
            # Walker2d-v5 v5: no healthy bonus on the unhealthy step
            assert not env.physics.is_healthy()
            break
    else:
        pytest.fail("random torques did not make the walker fall")


# --- task semantics ---------------------------------------------------------------------
def test_observation_dict_contract():
    env = load(random=3)
    obs = env.reset().observation
    assert list(obs) == ["observation", "behavior", "x_position"]
    assert obs["observation"].shape == (17,) and obs["observation"].dtype == np.float64
    assert obs["behavior"].shape == (6,) and obs["x_position"].shape == (1,)
    data = env.physics.data
    data.qvel[:] = np.linspace(-30, 30, 9)  # clip(qvel, -10, 10) in the observation
    obs = env.task.get_observation(env.physics)
    np.testing.assert_array_equal(obs["observation"][:8], data.qpos[1:])
    np.testing.assert_array_equal(obs["observation"][8:], np.clip(data.qvel, -10, 10))
    np.testing.assert_array_equal(obs["behavior"], data.qpos[3:9])
    assert obs["x_position"][0] == data.qpos[0]
    spec = env.action_spec()
    assert spec.shape == (6,)
    np.testing.assert_array_equal(spec.minimum, -1.0)
    np.testing.assert_array_equal(spec.maximum, 1.0)


def test_reward_is_displacement_over_dt_plus_healthy_minus_ctrl_cost():
    env = load(random=4)
    env.reset()
    x0 = env.physics.x_position()
    action = np.array([0.5, -2.0, 0.1, 0.0, 1.0, -0.3])  # -2.0 is clamped by MuJoCo
    ts = env.step(action)
    expected = (env.physics.x_position() - x0) / 0.008 + 1.0 - 1e-3 * np.sum(action ** 2)
    assert ts.reward == pytest.approx(expected, abs=1e-12)


def test_reset_noise_and_seeding():
    qpos0 = load(random=0).physics.model.qpos0.copy()
    inits = []
    for seed in (7, 7, 8):
        env = load(random=seed)
        env.reset()
        d = env.physics.data
        inits.append(np.concatenate([d.qpos, d.qvel]))
        assert np.all(np.abs(d.qpos - qpos0) <= 0.005) and np.all(np.abs(d.qvel) <= 0.005)
        assert np.any(d.qpos != qpos0) and np.any(d.qvel != 0)
    np.testing.assert_array_equal(inits[0], inits[1])
    assert np.all(inits[0] != inits[2])
    actions = np.random.default_rng(0).uniform(-1, 1, (60, 6))
    obs_a, rew_a = _rollout(load(random=7), actions)
    obs_b, rew_b = _rollout(load(random=7), actions)
    obs_c, _ = _rollout(load(random=8), actions)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(rew_a, rew_b)
    assert not np.array_equal(obs_a[:5], obs_c[:5])


def test_episode_lasts_exactly_1000_steps_when_held_healthy():
    env = load(random=5)
    env.reset()
    pose = env.physics.model.qpos0.copy()
    steps, ts = 0, None
    while True:
        ts = env.step(np.zeros(6))
        steps += 1
        if ts.last():
            break
        # hold the walker upright: put it back into its standing pose (time runs on)
        env.physics.data.qpos[:] = pose
        env.physics.data.qvel[:] = 0.0
        assert steps < EPISODE_STEPS + 5, "episode did not end"
    assert steps == EPISODE_STEPS == 1000
    assert ts.discount == 1.0  # time limit: truncated, not terminated
    assert env.physics.control_step() == 1000


def test_termination_discounts():
    env = load(random=6, episode_steps=3)
    env.reset()
    task, physics = env.task, env.physics
    assert task.get_termination(physics) is None
    for z, angle, healthy in [(0.8, 0.0, False), (0.81, 0.0, True), (1.99, 0.0, True),
                              (2.0, 0.0, False), (1.2, 0.99, True), (1.2, -1.0, False)]:
        physics.data.qpos[1:3] = z, angle
        assert physics.is_healthy() == healthy, (z, angle)
        assert task.get_termination(physics) == (None if healthy else 0.0)
    physics.data.qpos[1:3] = 1.2, 0.0
    physics.data.time = 3 * N_SUB_STEPS * physics.timestep()
    assert task.get_termination(physics) == 1.0
    physics.data.qpos[1] = 0.5  # a fall on the last step is a termination, as in Gymnasium
    assert task.get_termination(physics) == 0.0


def test_bad_task_and_fixed_env_kwargs_raise():
    with pytest.raises(ValueError, match="unknown task 'run'"):
        load("run")
    with pytest.raises(ValueError, match="n_sub_steps"):
        load(environment_kwargs={"n_sub_steps": 2})
    with pytest.raises(ValueError, match="episode_steps"):
        load(episode_steps=0)


# --- scenarios --------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["X", "", "L6", "L-1", "Lx", "H0", "H-2", "Hnan", "Hinf",
                                  "S90", "S-90", "S", "s5", "N1"])
def test_bad_scenario_names_raise_listing_forms(name):
    with pytest.raises(UnknownScenarioError) as info:
        SCENARIOS.parse(name)
    message = str(info.value)
    assert repr(name) in message
    for form in ("N", "L<j>", "H<l>", "S<d>"):
        assert form in message
    with pytest.raises(UnknownScenarioError):
        load(scenario=name)


def test_scenario_names_and_default_set():
    assert SCENARIOS.parse("H5.0").name == "H5"
    assert SCENARIOS.parse("S+5").name == "S5"
    assert SCENARIOS.parse("S-2.5").params["degrees"] == -2.5
    assert SCENARIOS.parse("H1.5").params["radius"] == pytest.approx(0.0075)
    assert SCENARIOS.parse("L4").params["actuator"] == "leg_left_joint"
    defaults = SCENARIOS.default_set
    assert {"N", "L0", "L5", "H8", "S-5"} <= set(defaults)
    for name in defaults:
        env = load(scenario=name, random=0)  # every default scenario compiles and steps
        env.reset()
        env.step(np.zeros(6))


@pytest.mark.parametrize("joint", range(6))
def test_limited_joint_changes_only_its_ctrlrange(joint):
    model = load(scenario=f"L{joint}", random=0).physics.model
    expected = np.tile([-1.0, 1.0], (6, 1))
    expected[joint] = [-0.01, 0.01]
    np.testing.assert_array_equal(model.actuator_ctrlrange, expected)
    assert model.id2name(model.actuator_trnid[joint, 0], "joint") == ACTUATORS[joint]


def test_L3_bounds_joint_3_actuator_force():
    forces = {}
    for name in ("N", "L3"):
        env = load(scenario=name, random=0)
        env.reset()
        dof = env.physics.model.jnt_dofadr[env.physics.model.name2id("thigh_left_joint",
                                                                     "joint")]
        qfrc, act = [], []
        for t in range(40):
            sign = 1.0 if (t // 10) % 2 == 0 else -1.0
            env.step(sign * np.ones(6))
            qfrc.append(env.physics.data.qfrc_actuator[dof])
            act.append(env.physics.data.actuator_force.copy())
        forces[name] = (np.array(qfrc), np.array(act))
    qfrc, act = forces["L3"]
    assert np.max(np.abs(act[:, 3])) <= 0.01 + 1e-12
    assert np.max(np.abs(qfrc)) <= 0.01 * GEAR + 1e-9
    assert np.max(np.abs(qfrc)) == pytest.approx(0.01 * GEAR)  # saturated at the limit
    assert np.max(np.abs(act[:, [0, 1, 2, 4, 5]])) == pytest.approx(1.0)  # others unlimited
    assert np.max(np.abs(forces["N"][0])) == pytest.approx(GEAR)


def test_H20_has_torso_radius_0_1_and_is_heavier():
    models = {name: load(scenario=name, random=0).physics.model for name in ("N", "H5", "H20")}
    sizes = {name: m.geom_size[m.name2id("torso_geom", "geom")] for name, m in models.items()}
    masses = {name: m.body_mass[m.name2id("torso", "body")] for name, m in models.items()}
    assert sizes["H20"][0] == pytest.approx(0.1)
    assert sizes["H20"][1] == sizes["N"][1]  # same length: still from z 1.05 to 1.45
    assert masses["H5"] < masses["N"] < masses["H20"]
    for name, (r, h, _) in sizes.items():  # mass from density 1000 (capsule volume)
        assert masses[name] == pytest.approx(1000 * (math.pi * r ** 2 * 2 * h
                                                     + 4 / 3 * math.pi * r ** 3))
    assert models["N"].body_mass.sum() < models["H20"].body_mass.sum()
    np.testing.assert_array_equal(load(scenario="H10", random=0).physics.model.body_mass,
                                  models["N"].body_mass)


def test_S10_tilts_gravity_and_a_passive_walker_drifts_backwards():
    g = {name: load(scenario=name, random=0).physics.model.opt.gravity.copy()
         for name in ("N", "S10", "S-10")}
    for name, deg in (("S10", 10.0), ("S-10", -10.0)):
        assert np.linalg.norm(g[name]) == pytest.approx(9.81)
        assert g[name][1] == 0.0
        # angle from straight down, signed: uphill (d > 0) means a backward (-x) pull
        assert math.degrees(math.atan2(-g[name][0], -g[name][2])) == pytest.approx(deg)
    assert g["S10"][0] < 0 < g["S-10"][0]
    drift = {}
    for name in ("N", "S10", "S-10"):
        env = load(scenario=name, random=11)  # same seed: same initial state
        env.reset()
        x0 = env.physics.x_position()
        for _ in range(25):
            env.step(np.zeros(6))
        drift[name] = env.physics.x_position() - x0
    assert drift["S10"] < drift["N"] - 0.02
    assert drift["S-10"] > drift["N"] + 0.02


def test_user_scenario_object_edits_the_mjcf():
    def slippery(root, *, friction):
        for geom in ("foot_geom", "foot_left_geom"):
            root.find("geom", geom).friction = (friction, 0.1, 0.1)

    scenario = Scenario(name="ICE", kind="ice", mjcf_edit=functools.partial(slippery,
                                                                            friction=0.05))
    xml, assets = get_model_and_assets(scenario)
    assert "0.05" in xml and assets == {}
    model = load(scenario=scenario, random=0).physics.model
    assert model.geom_friction[model.name2id("foot_geom", "geom"), 0] == 0.05


def _set_foot_friction(root, *, friction):
    root.find("geom", "foot_geom").friction = (friction, 0.1, 0.1)


def test_a_scenario_name_is_parsed_once_per_environment():
    calls = []

    def counted(match):
        calls.append(match.group(0))
        k = int(match.group(1))
        return Scenario(name=match.group(0), kind="counted",
                        mjcf_edit=MjcfEdit.of(_set_foot_friction, friction=k / 10))

    SCENARIOS.register("counted", r"C(\d)", counted, usage="C<k> (test form)")
    try:
        model = load(scenario="C2", random=0).physics.model
        assert calls == ["C2"]
        assert model.geom_friction[model.name2id("foot_geom", "geom"), 0] == 0.2
        load(scenario=SCENARIOS.parse("C3"), random=0)  # an object is used as given
        assert calls == ["C2", "C3"]
    finally:
        SCENARIOS.unregister("counted")


def test_built_in_models_are_cached_by_edit_value_and_other_edits_are_not():
    l3 = SCENARIOS.parse("L3")
    assert l3 == SCENARIOS.parse("L3") and l3.mjcf_edit == SCENARIOS.parse("L3").mjcf_edit
    assert get_model_and_assets(l3)[0] is get_model_and_assets("L3")[0]  # cached text
    assert SCENARIOS.parse("L2").mjcf_edit != l3.mjcf_edit
    edits = []
    plain = Scenario(name="P", kind="plain", mjcf_edit=lambda root: edits.append(root))
    get_model_and_assets(plain)
    get_model_and_assets(plain)
    assert len(edits) == 2  # a plain function is applied anew each time


# --- descriptor -------------------------------------------------------------------------
def test_descriptor_equals_hand_computation():
    env = load(random=12)
    ts = env.reset()
    rng = np.random.default_rng(5)
    behavior = []
    while len(behavior) < 15:
        ts = env.step(rng.uniform(-1, 1, 6))
        behavior.append(ts.observation["behavior"])
        np.testing.assert_array_equal(behavior[-1], env.physics.data.qpos[3:9])
        assert not ts.last()
    behavior = np.stack(behavior)
    expected = []
    for op in (lambda a, b: abs(b - a), lambda a, b: abs(b + a)):
        for i, j in ((0, 3), (1, 4), (2, 5)):
            total = 0.0
            for row in behavior:
                total += op(row[i], row[j])
            expected.append(total)
    np.testing.assert_allclose(raw_descriptor(behavior), expected, rtol=1e-13)
    assert raw_descriptor(behavior[:1]) == pytest.approx(
        np.abs(np.r_[behavior[0, 3:] - behavior[0, :3], behavior[0, 3:] + behavior[0, :3]]))


def test_descriptor_hand_values_and_bad_input():
    phi = np.array([[0.1, -0.2, 0.3, -0.4, 0.5, -0.6],
                    [-1.0, -1.0, 0.0, 0.0, -2.0, 0.5]])
    # d(0,3) = |-0.4-0.1| + |0+1| = 1.5; d(1,4) = 0.7 + 1.0; d(2,5) = 0.9 + 0.5
    # s(0,3) = 0.3 + 1.0; s(1,4) = 0.3 + 3.0; s(2,5) = 0.3 + 0.5
    np.testing.assert_allclose(raw_descriptor(phi), [1.5, 1.7, 1.4, 1.3, 3.3, 0.8])
    with pytest.raises(ValueError, match=r"shape \(T, 6\)"):
        raw_descriptor(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="non-finite"):
        raw_descriptor(np.full((2, 6), np.nan))


def test_descriptor_space_quantisation():
    space = DESCRIPTOR_SPACE
    assert space.name == "walker2d_joint_sums" and space.version >= 1
    assert space.grid_shape == (5,) * 6
    low, high = np.array(space.low), np.array(space.high)
    step = (high - low) / 4
    raws = np.stack([low, high, low + 2 * step, low + 1.49 * step, low + 1.51 * step,
                     low - 1.0, high + 1e6, low + 0.5 * step])
    expected = np.array([0, 4, 2, 1, 2, 0, 4, 1])  # nearest of 5 values; ties go up; clipped
    np.testing.assert_array_equal(space.index(raws), np.repeat(expected[:, None], 6, axis=1))
    # a standing walker's sums stay in the lowest cells; the sums grow with episode length
    assert np.all(space.index(raw_descriptor(np.zeros((EPISODE_STEPS, 6)))) == 0)


def test_maps_made_under_the_version_1_bounds_load_with_their_own_cells(tmp_path):
    """The domain's space is version 2 (from trained policies); a map saved under version 1
    keeps its bounds, so its elites stay in the cells they were filed in."""
    import torch
    from tensordict import TensorDict

    from mmprl_rl.archive import GridArchive
    from mmprl_rl.networks import build_actor, build_critic, domain_network

    assert (DESCRIPTOR_SPACE.version, DESCRIPTOR_SPACE_V1.version) == (2, 1)
    assert DESCRIPTOR_SPACE.name == DESCRIPTOR_SPACE_V1.name
    cfg = domain_network("walker2d")
    old = GridArchive(DESCRIPTOR_SPACE_V1, network_config=cfg, domain="walker2d")
    raw = np.array([[300.0, 200.0, 250.0, 600.0, 500.0, 450.0]])  # a walker's sums
    snap = TensorDict({"actor": TensorDict.from_module(build_actor(cfg)),
                       "critic": TensorDict.from_module(build_critic(cfg))})
    old.add(torch.stack([snap]), np.array([3.0]), raw)
    old.save(tmp_path / "map")
    loaded = GridArchive.load(tmp_path / "map", expected_domain="walker2d")
    assert loaded.descriptor_space == DESCRIPTOR_SPACE_V1
    assert loaded.cell_of(raw[0]) == (2, 2, 2, 2, 2, 2)  # v1: nearest of 0, 175, 350, ...
    assert tuple(DESCRIPTOR_SPACE.index(raw[0])) == (3, 1, 1, 4, 2, 2)  # v2: other cells
    assert len(loaded) == 1 and loaded.stats.obj_max == pytest.approx(3.0)


def test_full_torque_into_the_joint_limits_stops_at_them():
    """Every hinge driven at full torque ends at its range, not beyond (the limits hold).

    Gymnasium's Walker2d-v5 uses MuJoCo's soft limits: during the fall the joints overshoot
    by up to 0.4 rad (the same in Gymnasium's own env, measured), and once the walker lies
    still they sit 0.02-0.04 rad past the bound. Without the limits they would turn on
    until the bodies collide, far past the range.
    """
    env = load(scenario="N", random=0)
    physics = env.physics
    ends = {}
    for push in (1.0, -1.0):
        env.reset()
        physics.data.ctrl[:] = push
        physics.step(2500)
        for name in ACTUATORS:
            lo, hi = physics.named.model.jnt_range[name]
            q = float(physics.named.data.qpos[name][0])
            assert lo - 0.05 < q < hi + 0.05, (name, push, q, (lo, hi))
            at = min((abs(q - lo), "lo"), (abs(q - hi), "hi"))
            assert at[0] < 0.05, (name, push, q, (lo, hi))
            ends.setdefault(name, set()).add(at[1])
    assert all(bounds == {"lo", "hi"} for bounds in ends.values()), ends
