# Tiny sizes: the whole DAG in minutes on 2 cores; used by the tests.
demos:
  episodes_per_task: 3
play:
  episodes_per_task: 1
  explore_episodes: 2
eval:
  n_seeds: 5
vision:
  steps: 30
worldmodel:
  pretrain_steps: 20
  finetune_steps: 20
  heldout_per_task: 1
  eval_keyframes: 4
  hidden: 32
synth:
  rollouts_per_episode: 1
  max_keyframes: 6
  previews: 2
policy:
  hidden: 32
  heads: 2
  layers: 1
  expert_layers: 1
  batch: 16
  steps: 20
  pretrain_steps: 20
  checkpoint_every: 10
phase1:
  steps: 10
evaluate:
  horizon_factor: 0.3
critic:
  threshold: 0.0   # the tiny smoke video model follows no instruction; keep every rollout so phase1 has data
idm:
  steps: 20
  batch: 16
  heldout_per_task: 1
peer:                  # a tiny ACT for a few steps: the stage end to end in under a minute (plumbing only)
  steps: 4
  batch: 8
  dim_model: 32
  n_heads: 2
  dim_feedforward: 64
  n_encoder_layers: 1
  n_vae_encoder_layers: 1
  n_action_steps: 4
