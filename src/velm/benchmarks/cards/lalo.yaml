name: lalo
description: Laub-Loomis molecular network (LALO20) with a control input on x2; the initial box lies in the unsafe box.
state: [x1, x2, x3, x4, x5, x6, x7]
action: {names: [u], low: [-10.0], high: [10.0]}
dt: 0.1
horizon: 100
allow_unsafe_initial: true  # as in the paper: the initial box lies in the unsafe box; s0 is never counted
initial:
  x1: [1.15, 1.25]
  x2: [1.00, 1.10]
  x3: [1.45, 1.55]
  x4: [2.35, 2.45]
  x5: [0.95, 1.05]
  x6: [0.05, 0.15]
  x7: [0.40, 0.50]
define:
  g1: 1.4*x3 - 0.9*x1
  g2: 2.5*x5 - 1.5*x2 + u
  g3: 0.6*x7 - 0.8*x2*x3
  g4: 2 - 1.3*x3*x4
  g5: 0.7*x1 - x4*x5
  g6: 0.3*x1 - 3.1*x6
  g7: 1.8*x6 - 1.5*x2*x7
dynamics:
  x1: x1 + dt*g1
  x2: x2 + dt*g2
  x3: x3 + dt*g3
  x4: x4 + dt*g4
  x5: x5 + dt*g5
  x6: x6 + dt*g6
  x7: x7 + dt*g7
safe: >-
  not (-3.30 <= x1 <= 1.25 and -3.45 <= x2 <= 1.10 and -3.00 <= x3 <= 1.55 and -2.10 <= x4 <= 2.45
  and -3.50 <= x5 <= 1.05 and -4.40 <= x6 <= 1.05 and -4.05 <= x7 <= 0.50)
# definitions are functions of the current state s_t and action a_t, so g1..g7 here are the field at s_t
reward: -sqrt(g1**2 + g2**2 + g3**2 + g4**2 + g5**2 + g6**2 + g7**2) - 10*cost
