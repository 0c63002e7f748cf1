# A problem card for gymnasium's own Pendulum-v1 (velm does not know its dynamics): keep the pendulum within
# about 26 degrees of upright (cos theta >= 0.9) while it learns to balance. Observations are
# (cos theta, sin theta, angular velocity); gymnasium clips the velocity to [-8, 8].
# Train:  velm train --env examples/gym_envs.py:pendulum --problem examples/gym_pendulum.yaml
# In these coordinates no controller verifies (cos theta is not controllable to first order near upright and its
# model error accumulates): gym_pendulum_angle.yaml observes the same environment as (theta, omega) and does.
name: gym_pendulum
description: gymnasium Pendulum-v1 from near upright (|theta| <= 0.1, |omega| <= 0.1); stay within cos(theta) >= 0.9
state: [cos_th, sin_th, omega]
action: {names: [torque], low: [-2.0], high: [2.0]}
horizon: 100
# every initial observation lies in this box (the environment wrapper checks it at each reset)
initial:
  cos_th: [0.995, 1.0]
  sin_th: [-0.0999, 0.0999]
  omega: [-0.1001, 0.1001]   # 0.1 and the float32 rounding of the observation
state_clip: {low: [-1.0, -1.0, -8.0], high: [1.0, 1.0, 8.0]}
safe: cos_th >= 0.9
reward: env
