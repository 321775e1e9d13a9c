# STEAM paper, "Maze": MAPF-GPT benchmark mazes with 64 and 80 agents.
maps: benchmark:mazes
environment: {on_target: nothing, collision_system: soft, max_episode_steps: 128, seed: 0,
              num_agents: {grid_search: [64, 80]}, map_name: {grid_search: ['validation-mazes-seed-.*']}}
algorithms:
  POLICY: {name: POLICY}
  POLICY-STEAM: {name: POLICY, steam: {alpha: 0.3, gamma_time: 4.0, gamma_dist: 4.0, update_interval: 5, reroute_check: false}}
