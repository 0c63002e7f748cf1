# All ten benchmarks x {velm, sac} x seeds 0, 1, 2 with the quick preset (grids/four_methods.yaml adds the
# spice and mbppo_lag baselines: the grid behind docs/results.md). Adding seeds and running it again into the same directory keeps the finished cells.
name: quick_all
benchmarks: [pendulum, acc, obstacle, obstacle_mid, road_2d, car_racing, cartpole, cartpole_move, cartpole_swing, lalo]
seeds: [0, 1, 2]
methods: [velm, sac]
preset: quick
backend: local
retries: 1
