# STEAM paper, PRIMAL2 "Dense maze": 40x40 mazes, obstacle density 0.3-0.8 (PRIMAL2's maze parameter,
# drawn per map from its seed), 32..160 agents, 256 steps (the paper's makespans reach ~250).
# Map seeds 1000.. keep them apart from the benchmark's validation seeds.
maps: {generator: maze, size: 40, density_range: [0.3, 0.8], count: 128, first_seed: 1000}
environment: {on_target: nothing, collision_system: soft, max_episode_steps: 256, seed: 0,
              num_agents: {grid_search: [32, 64, 128, 146, 160]}, map_name: {grid_search: ['maze-40x40-.*']}}
algorithms:
  POLICY: {name: POLICY}
  POLICY-STEAM: {name: POLICY, steam: {alpha: 0.3, gamma_time: 4.0, gamma_dist: 4.0, update_interval: 5, reroute_check: false}}
