# The video model that meets the world-model quality gates at the quick profile, regime 10 (README, "World model"):
# `runner.py stage=synthesize profile=quick regime=10 recipe=hand_delta`. A recipe sets keys after the profile and
# before the command line, so any of them can still be overridden there; the stage hashes are those of the same keys
# written out. It leaves the precision alone: on a CPU with native bfloat16 (AVX-512 BF16 or AMX) add
# `worldmodel.precision=bf16` (the README's bf16 results were built so); elsewhere float32 is faster.
worldmodel:
  base_motion_weight: 3   # the base video model weights its loss on moving cells too, so it learns the arm and cubes
  finetune_steps: 4500    # the longer fine-tune is what lifts replay consistency over half the oracle's
  track: true             # a gripper-track regressor plans where the gripper goes; the video draws it there
  track_play: true        # the regressor also learns from the base's play episodes in the regime's scenes
  track_hand: true        # the track carries the hand's position and finger gap, so the wrist view knows its height
  track_hand_delta: true  # the video reads the hand's states as changes from where each chunk starts
  track_motion: true      # the regressor reads the described motion (speed, height, timing): the expert's style
  guidance: 2.0           # classifier-free guidance on the prompt, chosen with the track by the critic's kept count
  track_guidance: 1.25    # the same on the track, against a branch without it
  sample_noise: 1         # each Euler step draws fresh noise in full (stochastic sampling); written 1, as the
                          # command line gives it, so the stage hashes match the results built with `=1`
synth:
  max_keyframes: 56       # full-length rollouts: every regime demo but one fits (the long two-goal tasks need it)
