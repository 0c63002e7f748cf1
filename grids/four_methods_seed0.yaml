# All ten benchmarks x {velm, sac, spice, mbppo_lag} with the quick preset, seed 0: the grid behind
# docs/results.md (one sitting on 2 cores). grids/four_methods.yaml adds seeds 1 and 2; run it into the same
# --out directory and the finished seed-0 cells are kept.
name: four_methods
benchmarks: [pendulum, acc, obstacle, obstacle_mid, road_2d, car_racing, cartpole, cartpole_move, cartpole_swing, lalo]
seeds: [0]
methods: [velm, sac, spice, mbppo_lag]
preset: quick
backend: local
retries: 1
