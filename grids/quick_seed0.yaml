# All ten benchmarks x {velm, sac} with the quick preset, seed 0 only: a one-sitting check of the whole
# pipeline (about 10 minutes on 2 cores); grids/four_methods.yaml is the grid behind docs/results.md.
name: quick_seed0
benchmarks: [pendulum, acc, obstacle, obstacle_mid, road_2d, car_racing, cartpole, cartpole_move, cartpole_swing, lalo]
seeds: [0]
methods: [velm, sac]
preset: quick
backend: local
retries: 1
