"""Environment factories for the example problem cards (gymnasium's own environments; velm only steps them)."""

import gymnasium as gym
import numpy as np


class _NearUpright(gym.Wrapper):
    """Pendulum-v1 started near upright: theta and its velocity uniform in [-0.1, 0.1] (gymnasium's own
    reset options)."""

    def reset(self, *, seed=None, options=None):
        return self.env.reset(seed=seed, options={"x_init": 0.1, "y_init": 0.1, **(options or {})})


class _AngleObservation(gym.ObservationWrapper):
    """Pendulum-v1's observation (cos theta, sin theta, omega) as (theta, omega), still float32: theta is
    atan2(sin, cos) unwrapped along the episode (continuous through +-pi, so that a swing over the bottom is no
    jump of 2 pi). The dynamics are gymnasium's, unchanged; only the coordinates the user observes in differ."""

    def __init__(self, env):
        super().__init__(env)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
        self._theta = None

    def reset(self, **kwargs):
        self._theta = None
        return super().reset(**kwargs)

    def observation(self, obs):
        theta = float(np.arctan2(obs[1], obs[0]))
        if self._theta is not None:   # the representative of theta nearest the previous one
            theta += 2 * np.pi * round((self._theta - theta) / (2 * np.pi))
        self._theta = theta
        return np.array([theta, obs[2]], dtype=np.float32)


def pendulum() -> gym.Env:
    return _NearUpright(gym.make("Pendulum-v1"))


def pendulum_angle() -> gym.Env:
    return _AngleObservation(pendulum())


def mountain_car() -> gym.Env:
    return gym.make("MountainCarContinuous-v0")
