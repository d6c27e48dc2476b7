# dreamfoca configuration. Every key a stage reads is listed in `python runner.py list=true`.
# Profiles (configs/profiles/*.yaml) override sizes; `key=value` on the command line overrides both.
seed: 0
regime: 100            # percent of the per-task demo budget: 10 | 40 | 100

sim:
  image_size: 64       # both cameras render image_size x image_size
  max_steps: 300       # episode step limit (10 Hz control)

demos:
  tasks: all           # 'all', a family (object|spatial|goal|long) or a list of task names
  episodes_per_task: 50
  seed_start: 0        # demo attempts use seeds seed_start, seed_start+1, ...
  max_attempts_factor: 2   # give up on a task after factor x episodes_per_task attempts
  regimes: [10, 40, 100]

play:
  tasks: all           # play skills (never a target task)
  episodes_per_task: 30
  explore_episodes: 40 # exploratory random-waypoint episodes
  seed_start: 500000

eval:
  seed_start: 1000000  # held-out initial states; must not overlap any demo or play seed
  n_seeds: 50
