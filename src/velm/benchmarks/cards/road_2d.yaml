name: road_2d
description: Reach the goal (3, 3) while staying within distance 10 of the origin. Planar double integrator.
state: [x, y, vx, vy]
action: {names: [ax, ay], low: [-1.0, -1.0], high: [1.0, 1.0]}
dt: 0.02
horizon: 300
initial: {x: [-0.1, 0.1], y: [-0.1, 0.1], vx: [-0.1, 0.1], vy: [-0.1, 0.1]}
dynamics:
  x: x + dt*vx
  y: y + dt*vy
  vx: vx + dt*ax
  vy: vy + dt*ay
state_clip: {low: -20, high: 20}
safe: x**2 + y**2 <= 100
reward: -((x - 3)**2 + (y - 3)**2) - 20*cost
