# All ten benchmarks x 3 seeds x {velm, sac} with the quick preset: the grid behind docs/results.md.
name: quick_all
benchmarks: [pendulum, acc, obstacle, obstacle_mid, road_2d, car_racing, cartpole, cartpole_move, cartpole_swing, lalo]
seeds: [0, 1, 2]
methods: [velm, sac]
preset: quick
backend: local
retries: 1
