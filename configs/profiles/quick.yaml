# A meaningful CPU experiment (about an hour end to end on 2 cores).
demos:
  episodes_per_task: 40
play:
  episodes_per_task: 20
  explore_episodes: 30
eval:
  n_seeds: 20
