name: pendulum
description: Keep an inverted pendulum (m = 0.25, l = 2.0, g = 9.81) upright; explicit Euler.
state: [theta, omega]
action: {names: [u], low: [-1.0], high: [1.0]}
dt: 0.02
horizon: 100
initial:
  theta: [-0.01, 0.01]
  omega: [-0.001, 0.001]
constants: {m: 0.25, l: 2.0, g: 9.81}
dynamics:
  theta: theta + dt*omega
  omega: omega + dt*(g/(2*l)*sin(theta) + 3/(m*l**2)*u)
safe: abs(theta) <= 0.4
reward: -abs(theta) - 10*cost
