# PRIMAL2 on one cell of the STEAM paper's Table I protocol (the warehouse, finish, 256 steps): alone,
# STEAM with the paper's rule and STEAM at its defaults (the re-route check), same episodes and keys.
maps: benchmark:warehouse
environment: {on_target: finish, collision_system: soft, max_episode_steps: 256,
              seed: {grid_search: [0, 1, 2, 3, 4, 5, 6, 7]},
              num_agents: {grid_search: [128]}, map_name: {grid_search: [wfi_warehouse]}}
algorithms:
  primal2: {name: primal2}
  primal2-STEAM-paper: {name: primal2, steam: {reroute_check: false}}
  primal2-STEAM: {name: primal2, steam: true}
