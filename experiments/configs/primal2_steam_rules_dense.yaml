# PRIMAL2 on one cell of the STEAM paper's Table I protocol (43x43 dense mazes, finish, 256 steps): alone,
# STEAM with the paper's rule and STEAM at its defaults (the re-route check), same episodes and keys.
maps: {generator: maze, size: 40, density_range: [0.3, 0.8], count: 8, first_seed: 1000}
environment: {on_target: finish, collision_system: soft, max_episode_steps: 256, seed: 0,
              num_agents: {grid_search: [64]}, map_name: {grid_search: ['maze-40x40-.*']}}
algorithms:
  primal2: {name: primal2}
  primal2-STEAM-paper: {name: primal2, steam: {reroute_check: false}}
  primal2-STEAM: {name: primal2, steam: true}
