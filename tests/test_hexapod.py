"""Behaviour of the hexapod domain (paper Sec. IV-A-1 and IV-B-1)."""

from __future__ import annotations

import numpy as np
import pytest

from domains.common.scenarios import UnknownScenarioError
from domains.hexapod import (
    DESCRIPTOR_SPACE,
    EPISODE_STEPS,
    JUMP_HEIGHT,
    REWARD_WEIGHTS,
    SCENARIOS,
    SURVIVAL_REWARD,
    load,
    raw_descriptor,
)
from domains.hexapod import model as hexapod_model
from domains.hexapod import terrain as terrain_lib
from domains.hexapod.gaits import TRIPODS, tripod_gait

ZERO = np.zeros(18)


def _rollout(env, actions):
    """Steps until the actions run out or the episode ends; returns the TimeSteps."""
    steps = [env.reset()]
    for a in actions:
        steps.append(env.step(a))
        if steps[-1].last():
            break
    return steps


def _warnings(env) -> int:
    return int(sum(w.number for w in env.physics.data.warning))


# --- standing, landing, walking --------------------------------------------------------------

def test_neutral_action_stands_a_whole_episode_at_the_papers_height():
    env = load("walk", scenario="N", random=0)
    steps = _rollout(env, [ZERO] * EPISODE_STEPS)
    assert len(steps) == EPISODE_STEPS + 1
    assert steps[-1].last() and steps[-1].discount == 1.0  # time limit, not a fall
    heights = np.array([ts.observation["observation"][0] for ts in steps[1:]])
    assert np.all((heights > 0.185) & (heights < 0.21)), (heights.min(), heights.max())
    assert abs(heights[-100:].mean() - 0.2) < 0.01
    assert np.all(steps[-1].observation["behavior"] == 1.0)
    assert abs(steps[-1].observation["x_position"][0]) < 0.01
    assert _warnings(env) == 0


def test_dropped_from_a_height_it_lands_and_stands():
    env = load("walk", scenario="N", random=1)
    env.reset()
    with env.physics.reset_context():
        env.physics.data.qpos[2] = 0.35
    contacts, heights = [], []
    for _ in range(60):  # 3 s
        ts = env.step(ZERO)
        assert not ts.last(), "a drop from 0.35 m must not end the episode"
        contacts.append(ts.observation["behavior"].sum())
        heights.append(ts.observation["observation"][0])
    assert contacts[0] == 0  # still in the air after the first control step
    assert heights[0] > 0.3
    assert np.all(np.array(contacts[-20:]) == 6)
    assert abs(heights[-1] - 0.197) < 0.01
    assert _warnings(env) == 0


def test_open_loop_tripod_gait_walks_forward_with_half_stance():
    env = load("walk", scenario="N", random=2)
    steps = _rollout(env, [tripod_gait(k * 0.05, frequency=1.0) for k in range(300)])
    assert len(steps) == 301 and not steps[-1].last()
    distance = steps[-1].observation["x_position"][0] - steps[0].observation["x_position"][0]
    assert distance > 1.5, distance  # 15 s of the 1 Hz gait; measured 2.4 m
    stance = raw_descriptor(np.stack([ts.observation["behavior"] for ts in steps[1:]]))
    assert np.all(np.abs(stance - 0.5) < 0.15), stance
    # The tripods alternate: while one is in the air the other stands.
    beh = np.stack([ts.observation["behavior"] for ts in steps[1:]])
    a, b = beh[:, list(TRIPODS[0])].sum(1), beh[:, list(TRIPODS[1])].sum(1)
    assert np.corrcoef(a, b)[0, 1] < -0.8
    assert np.mean(a + b >= 3) > 0.9
    assert DESCRIPTOR_SPACE.index(stance).tolist() == [2] * 6


def test_leg_numbering_and_joint_signs_follow_the_paper_figure():
    """Fig. 2: legs 0, 1, 2 on the robot's right (-y), 3, 4, 5 on its left; 0 and 3 in
    front. Positive coxa swings a foot forward, positive femur lifts it."""
    import mujoco

    env = load("walk", scenario="N", random=0)
    env.reset()
    m, d = env.physics.model.ptr, env.physics.data.ptr
    d.qpos[7:] = 0.0
    mujoco.mj_kinematics(m, d)

    def feet():
        return np.array([env.physics.named.data.site_xpos[f"foot_{k}"] for k in range(6)])

    neutral = feet()
    assert np.all(neutral[:3, 1] < -0.14) and np.all(neutral[3:, 1] > 0.14)
    assert neutral[0, 0] > 0.15 and neutral[3, 0] > 0.15  # front
    assert abs(neutral[1, 0]) < 1e-6 and abs(neutral[4, 0]) < 1e-6  # middle
    assert neutral[2, 0] < -0.15 and neutral[5, 0] < -0.15  # rear
    d.qpos[7::3] = 0.3  # every coxa
    mujoco.mj_kinematics(m, d)
    assert np.all(feet()[:, 0] > neutral[:, 0] + 0.02)
    d.qpos[7::3] = 0.0
    d.qpos[8::3] = 0.3  # every femur
    mujoco.mj_kinematics(m, d)
    assert np.all(feet()[:, 2] > neutral[:, 2] + 0.015)


# --- scenarios --------------------------------------------------------------------------------

def _foot_heights(env, steps=40):
    _rollout(env, [ZERO] * steps)
    p = env.physics
    return np.array([p.named.data.site_xpos[f"foot_{leg}"][2] for leg in range(6)])


def test_T3_shortens_leg_3_so_its_foot_no_longer_reaches_the_ground():
    intact = load("walk", scenario="N", random=0)
    damaged = load("walk", scenario="T3", random=0)
    feet_n, feet_t = _foot_heights(intact), _foot_heights(damaged)
    assert feet_n[3] < 0.015 and feet_t[3] > 0.15
    others = [0, 1, 2, 4, 5]
    assert np.all(feet_t[others] < 0.015)
    beh = damaged.task.get_observation(damaged.physics)["behavior"]
    assert beh[3] == 0 and np.all(beh[others] == 1)
    mass = damaged.physics.named.model.body_mass
    assert mass["tibia_3"] < 0.1 * hexapod_model.LINK_MASS
    assert mass["tibia_2"] == pytest.approx(hexapod_model.LINK_MASS)


def test_two_toe_scenario_is_unordered_and_shortens_exactly_those_legs():
    assert SCENARIOS.parse("T52") == SCENARIOS.parse("T25")
    assert SCENARIOS.parse("T52").name == "T25"
    assert SCENARIOS.parse("S05").name == "S5" and SCENARIOS.parse("D03").name == "D3"
    assert SCENARIOS.parse("S7.5").params["stair_amplitude"] == pytest.approx(0.075)
    env = load("walk", scenario="T52", random=0)
    half = env.physics.named.model.geom_size
    short = [leg for leg in range(6) if half[f"tibia_{leg}"][1] < 0.01]
    assert short == [2, 5]


def test_D2_returns_at_step_t_the_observation_of_step_t_minus_2():
    rng = np.random.default_rng(0)
    actions = [tripod_gait(k * 0.05) + rng.normal(0, 0.05, 18) for k in range(30)]
    plain = _rollout(load("walk", scenario="N", random=5), actions)
    late = _rollout(load("walk", scenario="D2", random=5), actions)
    assert len(plain) == len(late) == 31
    for t, ts in enumerate(late):
        expected = plain[max(0, t - 2)].observation["observation"]
        np.testing.assert_array_equal(ts.observation["observation"], expected)
        # behavior and x stay true (current), never delayed
        np.testing.assert_array_equal(ts.observation["behavior"],
                                      plain[t].observation["behavior"])
        np.testing.assert_array_equal(ts.observation["x_position"],
                                      plain[t].observation["x_position"])
    assert not np.array_equal(plain[5].observation["observation"],
                              plain[3].observation["observation"])


def test_a_users_own_scenario_object_edits_the_model_before_compiling():
    from dm_control import mjcf

    from domains.common.scenarios import Scenario

    def heavy(root):
        assert isinstance(root, mjcf.RootElement)  # the same tree type as the walker's
        root.find("geom", "torso").mass = 1.96

    env = load("walk", scenario=Scenario("H2", "heavy_body", {"terrain": "flat"},
                                         mjcf_edit=heavy), random=0)
    assert env.physics.named.model.body_mass["torso"] == pytest.approx(1.96)
    heights = [ts.observation["observation"][0] for ts in _rollout(env, [ZERO] * 40)[1:]]
    assert heights[-1] < 0.197  # the servos sag more under twice the weight
    assert not env.task.terminated(env.physics)


def test_built_in_toe_models_are_cached_by_edit_value():
    from domains.common.scenarios import MjcfEdit
    from domains.hexapod import get_model_and_assets

    t25 = SCENARIOS.parse("T25")
    assert isinstance(t25.mjcf_edit, MjcfEdit)
    assert t25.mjcf_edit == SCENARIOS.parse("T52").mjcf_edit
    xml, assets = get_model_and_assets(t25, "stairs")
    assert xml is get_model_and_assets("T52", "stairs")[0] and assets == {}
    assert xml != get_model_and_assets("T25")[0]  # another terrain, another model


def test_bad_names_raise_clear_errors():
    for bad in ("T33", "T6", "T07", "T123", "D0", "S0", "S-5", "S60", "X1", "", "n"):
        with pytest.raises(UnknownScenarioError, match="hexapod"):
            SCENARIOS.parse(bad)
    with pytest.raises(UnknownScenarioError, match="must differ"):
        SCENARIOS.parse("T33")
    with pytest.raises(UnknownScenarioError, match="T<x>"):
        SCENARIOS.parse("Q3")
    with pytest.raises(ValueError, match="unknown hexapod task 'run'"):
        load("run")
    with pytest.raises(ValueError, match="'ice'"):
        load("walk", terrain="ice")
    with pytest.raises(ValueError, match="staircase"):
        load("walk", scenario="S10", terrain="stairs")
    with pytest.raises(ValueError, match="shape"):
        raw_descriptor(np.ones((10, 5)))


def test_default_scenario_set_is_the_papers():
    names = SCENARIOS.default_set
    assert len(names) == 1 + 6 + 15 + 4 + 3
    assert {SCENARIOS.parse(n).name for n in names} == set(names)
    pairs = [n for n in names if n.startswith("T") and len(n) == 3]
    assert len(pairs) == 15 and "T03" in pairs and "T30" not in pairs


# --- terrain ----------------------------------------------------------------------------------

def test_training_stairs_lie_in_their_ranges_and_are_seeded_per_episode():
    env = load("walk", terrain="stairs", random=7)
    env.reset()
    first = list(env.task.terrain_steps)
    assert len(first) == terrain_lib.DEFAULT_STAIRS.n_steps
    for s in first:
        assert 0.02 <= s.height <= 0.1
        assert 4.0 <= s.y1 - s.y0 <= 12.0
        assert 0.1 <= s.x1 - s.x0 <= 1.0
        assert s.x0 >= 1.0 and s.y0 <= -1.0 and s.y1 >= 1.0
    p = env.physics
    # Flat first metre; the tallest box top seen by a ray where the boxes say it is.
    xy = np.array([[x, 0.0] for x in np.linspace(-0.5, 0.99, 20)])
    np.testing.assert_allclose(p.terrain_heights(xy), 0.0, atol=1e-9)
    xs = np.linspace(1.0, 44.0, 500)
    rays = p.terrain_heights(np.stack([xs, np.zeros_like(xs)], 1))
    np.testing.assert_allclose(rays, p.terrain_boxes.heights_at(xs, 0 * xs, 0.0), atol=1e-9)
    assert rays.max() > 0.02
    env.reset()
    assert env.task.terrain_steps != first  # new each episode
    again = load("walk", terrain="stairs", random=7)
    again.reset()
    assert again.task.terrain_steps == first  # same seed, same stairs
    other = load("walk", terrain="stairs", random=8)
    other.reset()
    assert other.task.terrain_steps != first


def test_staircase_steps_rise_by_at_most_a_and_go_up_and_down():
    env = load("walk", scenario="S10", random=3)
    env.reset()
    steps = env.task.terrain_steps
    heights = np.array([s.height for s in steps])
    rises = np.diff(heights)
    assert steps[0].x1 == pytest.approx(1.0) and heights[0] == 0.0
    assert np.all(np.abs(rises) <= 0.1 + 1e-12)
    assert (rises > 0).any() and (rises < 0).any()
    assert all(a.x1 == pytest.approx(b.x0) for a, b in zip(steps, steps[1:], strict=False))
    assert steps[-1].x1 > terrain_lib.TERRAIN_X_END
    xs = np.array([(s.x0 + s.x1) / 2 for s in steps[1:40]])
    np.testing.assert_allclose(env.physics.terrain_heights(np.stack([xs, 0 * xs], 1)),
                               heights[1:40], atol=1e-9)


def test_grid_heights_see_a_step_in_front_and_the_robot_stands_on_a_moved_box():
    env = load("walk", terrain="stairs", random=0)
    env.reset()
    p = env.physics
    with p.reset_context():
        p.set_terrain([terrain_lib.Step(0.1, 1.0, -2.0, 2.0, 0.05)])
    grid = env.task.get_observation(p)["observation"][29:41].reshape(4, 3)  # x-major rows
    h = p.body_height()
    np.testing.assert_allclose(grid[:3], h, atol=1e-9)  # x = -0.15, -0.05, 0.05
    np.testing.assert_allclose(grid[3], h - 0.05, atol=1e-9)  # x = 0.15: on the step
    # The grid turns with the body's heading: facing +y, the front row looks at +y.
    with p.reset_context():
        p.set_terrain([terrain_lib.Step(-2.0, 2.0, 0.1, 1.0, 0.05)])
        p.data.qpos[3:7] = (np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4))
    grid = env.task.get_observation(p)["observation"][29:41].reshape(4, 3)
    np.testing.assert_allclose(grid[3] - grid[0], -0.05, atol=1e-9)
    np.testing.assert_allclose(grid[:3], p.body_height(), atol=1e-9)
    with p.reset_context():
        p.data.qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
    # Collisions see the moved box too: dropped onto a box it stands on its top.
    with p.reset_context():
        p.set_terrain([terrain_lib.Step(-1.0, 1.0, -1.0, 1.0, 0.08)])
        p.data.qpos[2] = 0.33
    for _ in range(40):
        ts = env.step(ZERO)
        assert not ts.last()
    assert p.body_position()[2] == pytest.approx(0.08 + 0.197, abs=0.01)
    assert p.body_height() == pytest.approx(0.197, abs=0.01)


# --- determinism, stability -------------------------------------------------------------------

def test_same_seed_same_rollout_different_seed_different_start():
    def run(seed):
        env = load("walk", terrain="stairs", random=seed)
        rng = np.random.default_rng(0)
        steps = _rollout(env, [rng.uniform(-0.785, 0.785, 18) for _ in range(100)])
        return (np.stack([ts.observation["observation"] for ts in steps]),
                np.array([ts.reward for ts in steps[1:]]))

    (obs_a, rew_a), (obs_b, rew_b), (obs_c, _) = run(4), run(4), run(5)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(rew_a, rew_b)
    assert not np.array_equal(obs_a[0], obs_c[0])


def test_random_actions_raise_no_mujoco_warnings():
    env = load("walk", terrain="stairs", random=11)
    rng = np.random.default_rng(1)
    env.reset()
    for k in range(600):
        a = rng.uniform(-0.785, 0.785, 18) if k % 2 else rng.choice([-0.785, 0.785], 18)
        if env.step(a).last():
            env.reset()
        assert np.all(np.isfinite(env.physics.data.qvel))
    assert _warnings(env) == 0


# --- observation, reward, termination ---------------------------------------------------------

def test_observation_layout_is_the_papers_41_entries():
    env = load("walk", scenario="N", random=0)
    ts = _rollout(env, [ZERO] * 20)[-1]
    obs, p = ts.observation["observation"], env.physics
    assert obs.shape == (41,) and obs.dtype == np.float64
    assert obs[0] == pytest.approx(p.body_position()[2])  # flat: height = z
    assert np.linalg.norm(obs[1:5]) == pytest.approx(1.0)
    np.testing.assert_array_equal(obs[5:23], p.joint_angles())
    np.testing.assert_array_equal(obs[23:29], ts.observation["behavior"])
    np.testing.assert_allclose(obs[29:41], obs[0], atol=1e-9)  # flat ground under the grid
    assert list(ts.observation) == ["observation", "behavior", "x_position"]
    assert ts.observation["x_position"][0] == p.body_x() == p.body_position()[0]
    legs, body = p.terrain_contacts()
    np.testing.assert_array_equal(legs, ts.observation["behavior"])
    assert body is p.body_touches_terrain() is False
    angles = np.linspace(-0.5, 0.5, 18)
    p.set_joint_angles(angles)
    np.testing.assert_array_equal(p.joint_angles(), angles)
    np.testing.assert_array_equal(p.named.data.qpos[list(hexapod_model.joint_names())], angles)


def test_reward_terms_and_weights():
    env = load("walk", scenario="N", random=0)
    _rollout(env, [ZERO] * 40)
    action = np.full(18, 0.1)
    ts = env.step(action)
    terms = env.task.reward_terms(env.physics)
    w0, w1, w2 = REWARD_WEIGHTS
    assert terms["survival"] == SURVIVAL_REWARD
    assert terms["contacts"] == ts.observation["behavior"].sum() > 0
    assert terms["phi_sq"] == pytest.approx(18 * 0.01)
    expected = (terms["dx"] + SURVIVAL_REWARD + w0 * terms["contacts"] - w1 * terms["tau_sq"]
                - w2 * terms["phi_sq"])
    assert ts.reward == pytest.approx(expected)
    assert terms["tau_sq"] == pytest.approx(np.sum(env.physics.joint_wrench_norms() ** 2))
    # tau is the joints' transmitted wrench: standing, the six coxa joints carry the plate.
    _rollout(env, [ZERO] * 40)
    wrenches = env.physics.joint_wrenches()
    coxa_z = sum(abs(wrenches[3 * leg, 2]) for leg in range(6))
    assert coxa_z == pytest.approx(hexapod_model.BODY_MASS * 9.81, rel=0.02)


def test_falling_over_or_jumping_ends_the_episode_without_survival_reward():
    env = load("walk", scenario="N", random=0)
    env.reset()
    with env.physics.reset_context():  # upside down, 0.3 m up
        env.physics.data.qpos[2] = 0.3
        env.physics.data.qpos[3:7] = (0.0, 1.0, 0.0, 0.0)
    ts = env.step(ZERO)
    assert ts.last() and ts.discount == 0.0
    assert env.task.reward_terms(env.physics)["survival"] == 0.0
    env.reset()
    with env.physics.reset_context():
        env.physics.data.qpos[2] = JUMP_HEIGHT + 0.3
    ts = env.step(ZERO)
    assert ts.last() and ts.discount == 0.0


def test_raw_descriptor_is_the_stance_fraction():
    beh = np.zeros((8, 6))
    beh[:, 0] = 1
    beh[:4, 1] = 1
    beh[:2, 2] = 1
    np.testing.assert_allclose(raw_descriptor(beh), [1, 0.5, 0.25, 0, 0, 0])
    assert DESCRIPTOR_SPACE.index(raw_descriptor(beh)).tolist() == [4, 2, 1, 0, 0, 0]
    assert DESCRIPTOR_SPACE.grid_shape == (5,) * 6


@pytest.mark.parametrize(("scenario", "terrain"), [("N", "stairs"), ("D2", None), ("S10", None)])
def test_make_env_passes_torchrl_check_env_specs(scenario, terrain):
    from torchrl.envs.utils import check_env_specs

    from mmprl_rl.sim.envs import make_env

    kwargs = {} if terrain is None else {"terrain": terrain}
    env = make_env("hexapod", scenario=scenario, seed=0, **kwargs)
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].shape == (41,) and td["behavior"].shape == (6,)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_position_targets_are_limited_to_the_papers_range(sign):
    """An action far outside [-0.785, 0.785] is clamped: the joints go to 0.785 rad.

    The joints' own ranges are wider (coxa +-1.0, femur and tibia +-1.6 rad), so a missing
    control limit would let them swing there.
    """
    env = load(scenario="N", random=0)
    env.reset()
    for _ in range(100):
        if env.step(np.full(18, 3.0 * sign)).last():  # (+: stretched legs can end it)
            break
    physics = env.physics
    np.testing.assert_allclose(physics.data.ctrl, np.full(18, 0.785 * sign), rtol=0, atol=1e-9)
    joints = physics.data.qpos[7:25]
    assert np.all(np.abs(joints - 0.785 * sign) < 0.1), joints
