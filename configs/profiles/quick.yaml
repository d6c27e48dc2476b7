# A meaningful CPU experiment on 2 cores.
demos:
  episodes_per_task: 50
play:
  tasks: multitask       # the base pretrains on every one- and two-step task of the target scenes (none a target
                         # task): adapted from it the baseline beats random init at regimes 10 and 100 (README)
  episodes_per_task: 20
  explore_episodes: 30
eval:
  n_seeds: 50            # initial states per task (LIBERO's standard): 500 paired trials per cell and seed
vision:
  steps: 2000
worldmodel:
  pretrain_steps: 1800
  finetune_steps: 1200
  heldout_per_task: 2
  eval_keyframes: 12
synth:
  rollouts_per_episode: 2
policy:
  pretrain_steps: 4500
  steps: 1600           # every method alike
phase1:
  steps: 1000
idm:
  steps: 4500            # fewer left the IDM undertrained: its labels too slow and not executable (README, `idm`)
peer:                    # ACT's transformer at 256 / 1024 (default 512 / 3200): 2.2x cheaper per sample on CPU
  dim_model: 256
  dim_feedforward: 1024
