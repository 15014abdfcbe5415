"""The vectorised normalisation gives the numbers CleanRL's wrapper stack gives, and bad env ids
fail before any work with a message that names the fix."""

import gymnasium as gym
import numpy as np
import pytest

from kippo.errors import EnvError
from kippo.envs import TrialEnvs, check_env_id, control_dt


def cleanrl_stack(env_id, gamma):
    env = gym.make(env_id)
    env = gym.wrappers.FlattenObservation(env)
    env = gym.wrappers.RecordEpisodeStatistics(env)
    env = gym.wrappers.ClipAction(env)
    env = gym.wrappers.NormalizeObservation(env)
    env = gym.wrappers.TransformObservation(env, lambda o: np.clip(o, -10, 10), env.observation_space)
    env = gym.wrappers.NormalizeReward(env, gamma=gamma)
    env = gym.wrappers.TransformReward(env, lambda r: np.clip(r, -10, 10))
    return env


@pytest.mark.parametrize("env_id", ["InvertedPendulum-v4", "LunarLanderContinuous-v3"])
def test_vectorised_statistics_match_gymnasium_wrappers(env_id):
    gamma, seeds, steps = 0.99, [3, 4], 400
    ours = TrialEnvs(env_id, len(seeds), gamma)
    refs = [cleanrl_stack(env_id, gamma) for _ in seeds]
    obs = ours.reset(seeds)
    ref_obs = [r.reset(seed=s)[0] for r, s in zip(refs, seeds)]
    np.testing.assert_array_equal(obs, np.stack(ref_obs))
    rng = np.random.default_rng(0)
    n_episodes = 0
    for _ in range(steps):
        a = rng.uniform(-2, 2, size=(len(seeds), ours.act_dim)).astype(np.float32)  # beyond the box: clipped
        res = ours.step(a)
        ended = {s: (ret, length) for s, ret, length in res.episodes}
        for s, ref in enumerate(refs):
            o, r, te, tr, info = ref.step(a[s])
            np.testing.assert_allclose(res.final_obs[s], o, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(res.reward[s], r, rtol=1e-6, atol=1e-7)
            assert res.terminated[s] == te and res.truncated[s] == tr
            if te or tr:
                n_episodes += 1
                assert ended[s][0] == pytest.approx(float(info["episode"]["r"]), rel=1e-6)
                assert ended[s][1] == int(info["episode"]["l"])
                o, _ = ref.reset()  # same-step autoreset: the reset obs comes with this step
            np.testing.assert_allclose(res.obs[s], o, rtol=1e-6, atol=1e-6)
    assert n_episodes >= 2, "the test must cross episode boundaries"


def test_discrete_action_env_is_refused():
    with pytest.raises(EnvError, match="Box action space"):
        check_env_id("CartPole-v1")


def test_unknown_env_id_is_refused():
    with pytest.raises(EnvError, match="unknown or unavailable environment"):
        check_env_id("NoSuchEnv-v9")


def test_control_dt():
    env = check_env_id("Hopper-v4")
    assert control_dt(env) == pytest.approx(0.002 * 4)
    env = check_env_id("LunarLanderContinuous-v3")
    assert control_dt(env) == pytest.approx(1 / 50)


def test_control_dt_of_an_env_without_one_is_one_step_with_a_warning():
    import gymnasium as gym

    class NoClock(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (2,))
        action_space = gym.spaces.Box(-1, 1, (1,))
        metadata = {}

    with pytest.warns(UserWarning, match="taking dt = 1.0"):
        assert control_dt(NoClock()) == 1.0
