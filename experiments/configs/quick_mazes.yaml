# A small pogema-toolbox style config: greedy with and without STEAM on 8 benchmark mazes.
maps: benchmark:mazes
environment:
  name: Environment
  on_target: nothing
  max_episode_steps: 128
  observation_type: MAPF
  collision_system: soft
  seed: 0
  num_agents:
    grid_search: [16, 32]
  map_name:
    grid_search: ['validation-mazes-seed-00[0-7]']
algorithms:
  greedy:
    name: greedy
  greedy-STEAM:
    name: greedy
    steam: {alpha: 0.3, gamma_time: 4.0, gamma_dist: 4.0, update_interval: 5}
