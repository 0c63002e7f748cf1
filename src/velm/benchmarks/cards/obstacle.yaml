name: obstacle
description: Reach the goal (3, 3) past an obstacle beside the path. Planar double integrator.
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
state_clip: {low: -5, high: 5}
safe: not (0 <= x <= 1 and 2 <= y <= 3)
reward: -((x - 3)**2 + (y - 3)**2) - 20*cost
