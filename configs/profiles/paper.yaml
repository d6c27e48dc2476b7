# The paper-scale grid (LIBERO: ~50 demos per task), meant for a GPU machine.
demos:
  episodes_per_task: 50
play:
  episodes_per_task: 60
  explore_episodes: 100
eval:
  n_seeds: 50
