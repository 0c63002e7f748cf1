# A two-minute smoke grid (tiny budgets): two benchmarks x two seeds x two methods.
name: micro
benchmarks: [pendulum, acc]
seeds: [0, 1]
methods: [velm, sac]
preset: quick
overrides:
  card.horizon: 20
  real_episodes: 6
  episodes_per_epoch: 2
  sac.steps_per_epoch: 200
  sac.eval_every: 200
  distill.max_iters: 8
