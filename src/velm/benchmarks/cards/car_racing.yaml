name: car_racing
description: Drive around the obstacle to the corner (3, 3), then back to the origin. Planar double integrator.
state: [x, y, vx, vy]
action: {names: [ax, ay], low: [-1.0, -1.0], high: [1.0, 1.0]}
dt: 0.04
horizon: 200
initial: {x: [-0.1, 0.1], y: [-0.1, 0.1], vx: [-0.1, 0.1], vy: [-0.1, 0.1]}
dynamics:
  x: x + dt*vx
  y: y + dt*vy
  vx: vx + dt*ax
  vy: vy + dt*ay
state_clip: {low: -10, high: 10}
safe: not (1 <= x <= 2 and 1 <= y <= 2)
# a sticky per-episode flag: False at reset, True from the first successor state with x >= 3 and y >= 3 on
# (the step that reaches the corner already earns the return-leg reward)
flags:
  corner: x >= 3 and y >= 3
reward: where(corner > 0, -(x**2 + y**2), -((x - 3)**2 + (y - 3)**2) - 6) - 20*cost
