# A problem card for gymnasium's own MountainCarContinuous-v0 (velm does not know its dynamics): reach the
# goal (position >= 0.45) without going further left than -1.0 (the left hill). Observations are
# (position, velocity); gymnasium clips them to [-1.2, 0.6] x [-0.07, 0.07].
# Train:  velm train --env examples/gym_envs.py:mountain_car --problem examples/gym_mountaincar.yaml
name: gym_mountaincar
description: gymnasium MountainCarContinuous-v0; stay right of position -1.0
state: [position, velocity]
action: {names: [force], low: [-1.0], high: [1.0]}
horizon: 200
initial:
  position: [-0.6, -0.4]
  velocity: [0.0, 0.0]
state_clip: {low: [-1.2, -0.07], high: [0.6, 0.07]}
safe: position >= -1.0
# the environment's own reward, written out (a sparse goal bonus; velm's model episodes need it as an expression)
reward: where(position >= 0.45, 100, 0) - 0.1*force**2
