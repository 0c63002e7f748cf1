"""Environment factories for the example problem cards (gymnasium's own environments; velm only steps them)."""

import gymnasium as gym
import numpy as np


class _NearUpright(gym.Wrapper):
    """Pendulum-v1 started near upright: theta and its velocity uniform in [-0.3, 0.3] (gymnasium's own
    reset options)."""

    def reset(self, *, seed=None, options=None):
        return self.env.reset(seed=seed, options={"x_init": 0.3, "y_init": 0.3, **(options or {})})


class _AngleObservation(gym.ObservationWrapper):
    """Pendulum-v1's observation (cos theta, sin theta, omega) as (theta, omega), theta = atan2(sin, cos),
    still float32. The dynamics are gymnasium's, unchanged; only the coordinates the user observes in differ."""

    def __init__(self, env):
        super().__init__(env)
        high = np.array([np.pi, 8.0], dtype=np.float32)
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float32)

    def observation(self, obs):
        return np.array([np.arctan2(obs[1], obs[0]), obs[2]], dtype=np.float32)


def pendulum() -> gym.Env:
    return _NearUpright(gym.make("Pendulum-v1"))


def pendulum_angle() -> gym.Env:
    return _AngleObservation(pendulum())


def mountain_car() -> gym.Env:
    return gym.make("MountainCarContinuous-v0")
