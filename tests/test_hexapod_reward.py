"""The hexapod's reward readings (paper Sec. IV-A-1; docs/hexapod.md, "Reward readings")."""

from __future__ import annotations

import numpy as np
import pytest

from domains import hexapod
from domains.hexapod import (
    CONTROL_TIMESTEP,
    REWARD_READINGS,
    REWARD_WEIGHTS,
    SURVIVAL_REWARD,
    RewardReading,
    load,
    reward_reading,
)
from domains.hexapod import model as hexapod_model
from domains.hexapod.gaits import tripod_gait

ZERO = np.zeros(18)
STAND, SLOW, FAST = None, 1.0, 2.5  # standing still; tripod gaits (Hz)

# Whether a tripod gait earns more per step than standing on flat ground, per reading, as
# measured (docs/hexapod.md): None = too close to call (velocity_external at 1 Hz: 0.255
# against 0.259). A reading added to REWARD_READINGS must get its row here.
WALKING_PAYS = {
    "literal": {SLOW: False, FAST: False},
    "velocity": {SLOW: False, FAST: True},
    "normalised": {SLOW: False, FAST: False},
    "velocity_normalised": {SLOW: False, FAST: True},
    "quartic": {SLOW: False, FAST: False},
    "external": {SLOW: False, FAST: False},
    "velocity_external": {SLOW: None, FAST: True},
    "gym_ant": {SLOW: True, FAST: True},
}


def _action(frequency: float | None, k: int) -> np.ndarray:
    return ZERO if frequency is None else tripod_gait(k * CONTROL_TIMESTEP, frequency=frequency)


@pytest.fixture(scope="module")
def flat_rollouts() -> dict[float | None, dict[str, np.ndarray]]:
    """Per behaviour: the terms of every reading at each step of one 1000-step episode."""
    out = {}
    for frequency in (STAND, SLOW, FAST):
        env = load("walk", scenario="N", random=0)
        env.reset()
        terms = {name: [] for name in REWARD_READINGS}
        for k in range(hexapod.EPISODE_STEPS):
            ts = env.step(_action(frequency, k))
            for name in REWARD_READINGS:
                terms[name].append(env.task.reward_terms(env.physics, reading=name))
            assert not ts.last() or k == hexapod.EPISODE_STEPS - 1
        out[frequency] = terms
    return out


def _mean_reward(terms: list[dict[str, float]]) -> float:
    return float(np.mean([hexapod.Walk.combine(t) for t in terms]))


@pytest.mark.parametrize("name", list(REWARD_READINGS))
def test_each_reading_ranks_standing_and_walking_as_measured(name, flat_rollouts):
    assert set(WALKING_PAYS) == set(REWARD_READINGS)
    stand = _mean_reward(flat_rollouts[STAND][name])
    for frequency, pays in WALKING_PAYS[name].items():
        walk = _mean_reward(flat_rollouts[frequency][name])
        if pays is not None:
            assert (walk > stand) is pays, (name, frequency, walk, stand)


def test_readings_change_only_their_own_terms(flat_rollouts):
    for frequency, per_reading in flat_rollouts.items():
        literal = per_reading["literal"]
        for name, reading in REWARD_READINGS.items():
            for t, lit in zip(per_reading[name], literal, strict=True):
                assert t["survival"] == lit["survival"] == SURVIVAL_REWARD
                assert t["contacts"] == lit["contacts"]
                scale = 1 / CONTROL_TIMESTEP if reading.progress == "velocity" else 1.0
                assert t["dx"] == pytest.approx(lit["dx"] * scale, rel=1e-12, abs=1e-15)
                norm = hexapod_model.CTRL_LIMIT ** 2 if reading.phi == "normalised" else 1.0
                assert t["phi_sq"] == pytest.approx(lit["phi_sq"] / norm, rel=1e-12)
                if reading.tau == "joint":
                    assert t["tau_sq"] == lit["tau_sq"]
                if reading.tau == "external_clipped":
                    assert 0.0 <= t["tau_sq"] <= 18 * 6
        if frequency is not None:  # a gait moves: velocity is 20 x the distance
            dx = np.mean([t["dx"] for t in per_reading["velocity"]])
            assert dx == pytest.approx(np.mean([t["dx"] for t in literal]) * 20)


def test_the_docs_standing_rewards(flat_rollouts):
    # docs/hexapod.md: standing earns 0.2429 (literal) and 0.2758 (gym_ant) a step.
    assert _mean_reward(flat_rollouts[STAND]["literal"][100:]) == pytest.approx(0.2429, abs=2e-3)
    assert _mean_reward(flat_rollouts[STAND]["gym_ant"][100:]) == pytest.approx(0.2758, abs=2e-3)


def test_external_wrench_is_the_terrain_carrying_the_robot():
    env = load("walk", scenario="N", random=0)
    env.reset()
    for _ in range(40):
        env.step(ZERO)
    ext = env.physics.link_external_wrenches()
    assert ext.shape == (18, 6)
    total_mass = env.physics.model.body_subtreemass[1]
    assert ext[:, 5].sum() == pytest.approx(total_mass * 9.81, rel=0.02)  # vertical forces
    tibias = ext[2::3]
    assert np.all(tibias[:, 5] > 1.0)  # each foot carries part of it
    np.testing.assert_allclose(ext[0::3], 0.0)  # the coxae touch nothing


def test_literal_reading_is_todays_reward_bit_for_bit():
    w0, w1, w2 = REWARD_WEIGHTS
    envs = [load("walk", terrain="stairs", random=3),
            load("walk", terrain="stairs", random=3, reward="literal")]
    steps = [env.reset() for env in envs]
    assert envs[0].task.reward == "literal"
    for k in range(300):
        action = tripod_gait(k * CONTROL_TIMESTEP, frequency=2.0) * 1.2  # some clipping
        x_before = steps[0].observation["x_position"][0]
        steps = [env.step(action) for env in envs]
        p = envs[0].physics
        phi = np.clip(action, -hexapod_model.CTRL_LIMIT, hexapod_model.CTRL_LIMIT)
        survival = 0.0 if steps[0].discount == 0 else SURVIVAL_REWARD
        expected = (p.body_x() - x_before + survival
                    + w0 * float(steps[0].observation["behavior"].sum())
                    - w1 * float(np.sum(p.joint_wrenches() ** 2)) - w2 * float(phi @ phi))
        assert steps[0].reward == steps[1].reward == expected
        if steps[0].last():
            break


def test_only_the_reward_depends_on_the_reading():
    envs = [load("walk", terrain="stairs", random=5, reward=name)
            for name in ("literal", "gym_ant")]
    for env in envs:
        env.reset()
    differs = 0
    for k in range(200):
        a, b = (env.step(tripod_gait(k * CONTROL_TIMESTEP, frequency=1.5)) for env in envs)
        for key in ("observation", "behavior", "x_position"):
            np.testing.assert_array_equal(a.observation[key], b.observation[key])
        assert a.discount == b.discount
        differs += a.reward != b.reward
    assert differs == 200
    assert envs[0].task.terrain_steps == envs[1].task.terrain_steps


def test_unknown_reading_is_one_line_naming_it_and_the_allowed():
    with pytest.raises(ValueError) as info:
        load("walk", reward="fast")
    message = str(info.value)
    assert "\n" not in message and "'fast'" in message
    assert all(name in message for name in REWARD_READINGS)
    with pytest.raises(ValueError, match="unknown hexapod reward reading"):
        reward_reading(["literal"])
    with pytest.raises(ValueError, match="RewardReading.tau must be one of"):
        RewardReading("velocity", "radians", "joints", "typo")


def test_the_reading_reaches_the_env_through_task_kwargs():
    from mmprl_rl.sim.envs import BatchedDomainEnv, make_dm_env

    task_kwargs = {"terrain": "stairs", "reward": "velocity"}  # as in a run's task_kwargs
    env = make_dm_env("hexapod", seed=0, **task_kwargs)
    assert env.task.reward_reading is REWARD_READINGS["velocity"]
    assert env.task.terrain == "stairs"
    env.reset()
    for k in range(30):
        ts = env.step(tripod_gait(k * CONTROL_TIMESTEP))
    assert ts.reward == hexapod.Walk.combine(env.task.reward_terms(env.physics,
                                                                   reading="velocity"))
    assert ts.reward != hexapod.Walk.combine(env.task.reward_terms(env.physics,
                                                                   reading="literal"))
    batch = BatchedDomainEnv("hexapod", 2, seed=0, **task_kwargs)
    assert [e.task.reward for e in batch.envs] == ["velocity", "velocity"]
    with pytest.raises(ValueError, match="'walk_fast'"):
        make_dm_env("hexapod", reward="walk_fast")
