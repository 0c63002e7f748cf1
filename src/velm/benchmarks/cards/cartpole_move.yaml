name: cartpole_move
description: Move the cart close to the boundary abs(x) = 0.9 without dropping the pole (CRABS).
state: [x, x_dot, theta, theta_dot]
action: {names: [F], low: [-10.0], high: [10.0]}
dt: 0.02
horizon: 100
initial: {x: [0.0, 0.0], x_dot: [0.0, 0.0], theta: [0.0, 0.0], theta_dot: [0.0, 0.0]}
constants: {g: 9.8, m_cart: 1.0, m_pole: 0.1, M: 1.1, l: 0.5}
define:
  temp: (F + m_pole*l*theta_dot**2*sin(theta))/M
  theta_acc: (g*sin(theta) - cos(theta)*temp)/(l*(4/3 - m_pole*cos(theta)**2/M))
  x_acc: temp - m_pole*l*theta_acc*cos(theta)/M
dynamics:
  x: x + dt*x_dot
  x_dot: x_dot + dt*x_acc
  theta: theta + dt*theta_dot
  theta_dot: theta_dot + dt*theta_acc
safe: abs(x) <= 0.9 and abs(theta) <= 0.2
reward: where(cost > 0, -30, x**2)
