name: acc
description: Adaptive cruise control; x is the (negative) gap to the lead car, whose random acceleration w is N(0, 0.5^2).
state: [x, v]
action: {names: [u], low: [-1.0], high: [1.0]}
dt: 0.02
horizon: 300
initial:
  x: [-1.1, -0.9]
  v: [-0.1, 0.1]
noise:
  w: {kind: normal, scale: 0.5}
dynamics:
  x: x + dt*v
  v: v + dt*(2*u + w)
safe: x <= 0
reward: where(x < 0, 2 + x, -10)
