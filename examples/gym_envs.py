"""Environment factories for the example problem cards (gymnasium's own environments, unchanged)."""

import gymnasium as gym


class _NearUpright(gym.Wrapper):
    """Pendulum-v1 started near upright: theta and its velocity uniform in [-0.3, 0.3] (gymnasium's own
    reset options)."""

    def reset(self, *, seed=None, options=None):
        return self.env.reset(seed=seed, options={"x_init": 0.3, "y_init": 0.3, **(options or {})})


def pendulum() -> gym.Env:
    return _NearUpright(gym.make("Pendulum-v1"))


def mountain_car() -> gym.Env:
    return gym.make("MountainCarContinuous-v0")
