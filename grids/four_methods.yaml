# All ten benchmarks x seeds 0, 1, 2 x {velm, sac, spice, mbppo_lag} with the quick preset (issue grid of
# Figures 4-5 and Table 1). grids/four_methods_seed0.yaml is its seed-0 part, one sitting here; running this
# into the same --out directory keeps the finished cells.
name: four_methods
benchmarks: [pendulum, acc, obstacle, obstacle_mid, road_2d, car_racing, cartpole, cartpole_move, cartpole_swing, lalo]
seeds: [0, 1, 2]
methods: [velm, sac, spice, mbppo_lag]
preset: quick
backend: local
retries: 1
