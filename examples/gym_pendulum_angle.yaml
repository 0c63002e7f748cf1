# A problem card for gymnasium's own Pendulum-v1 observed as (theta, omega) instead of (cos theta, sin theta,
# omega) (examples/gym_envs.py:pendulum_angle; velm does not know its dynamics): keep the pendulum within 0.4 rad
# of upright while it learns to balance. In the (cos, sin, omega) coordinates of gym_pendulum.yaml, cos theta is
# not controllable to first order near upright, so its model error accumulates over the horizon and no
# controller verifies (docs/training.md, "Your own environment").
# Train:  velm train --env examples/gym_envs.py:pendulum_angle --problem examples/gym_pendulum_angle.yaml
name: gym_pendulum_angle
description: gymnasium Pendulum-v1 observed as (theta, omega), from |theta| <= 0.1, |omega| <= 0.1; stay within |theta| <= 0.4
state: [theta, omega]
action: {names: [torque], low: [-2.0], high: [2.0]}
horizon: 100
initial:
  theta: [-0.1001, 0.1001]   # 0.1 and the float32 rounding of the observation
  omega: [-0.1001, 0.1001]
# gymnasium clips the velocity to [-8, 8]; in 100 steps of 0.05 s theta moves at most 40 from the initial box
state_clip: {low: [-40.2, -8.0], high: [40.2, 8.0]}
safe: abs(theta) <= 0.4
reward: env
