# grids/quick_all.yaml (all ten benchmarks x {velm, sac} x seeds 0, 1, 2, quick preset) with the cartpole
# family's SAC in JAX (sbx-rl: pip install -e '.[jax]'): 16 model copies, 4 updates of 128 per step, learning
# rate 3e-4, up to 80 000 model steps per epoch with early stopping after 4 evaluations (32 000 steps) without
# improvement (their model returns are noisy early on). The quick preset's 20 000 SB3 steps leave
# those networks unsafe on the model (docs/training.md, "Policy training speed"); the other seven benchmarks
# keep the quick preset. The sac baseline of the three uses the same SAC. The grid behind docs/results.md.
# The model-gradient polish (polish.*, docs/training.md) is on with its defaults, except: off on acc and lalo,
# where the polished network goes where no verified tube follows it (the shield then replaced it on 45 % and
# 66 % of the steps), and on obstacle with margin 0.1 and no action headroom: its verified starts there are
# time-switched (no tracking controller needs the room) and its best path is bang-bang (with margin 0.3 and
# headroom 0.05 its rate was 0.170 and its return -704, with these settings 0.143 and -632; docs/results.md).
name: quick_all_sbx
benchmarks: [cartpole, cartpole_move, cartpole_swing, pendulum, acc, obstacle, obstacle_mid, road_2d, car_racing, lalo]
seeds: [0, 1, 2]
methods: [velm, sac]
preset: quick
backend: local
retries: 1
per_benchmark:
  cartpole: &sbx {sac.backend: sbx, sac.use_sde: false, sac.n_envs: 16, sac.gradient_steps: 4,
                  sac.learning_rate: 3.0e-4, sac.steps_per_epoch: 80000, sac.eval_every: 8000, sac.patience: 4}
  acc: {polish.iterations: 0}
  lalo: {polish.iterations: 0}
  obstacle: {polish.margin: 0.1, polish.headroom: 0.0}
  cartpole_move: *sbx
  cartpole_swing: *sbx
