# dreamfoca configuration. Every key a stage reads is listed in `python runner.py list=true`.
# Profiles (configs/profiles/*.yaml) override sizes; `key=value` on the command line overrides both.
seed: 0                # data, play, V, the base models, the video model and its synthetic set
train_seed: null       # seed of the per-run training and evaluation stages (policy, foca, phase1/2, idm, igm,
                       # evaluate, peer); null = seed. ablate's seeds vary it, so every seed shares the upstream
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
  tasks: all           # all: the primitive play skills (reach / lift / push / place, exploration) in the play
                       # scene; multitask: those + every other one- and two-step task of the target scenes
                       # (sim.tasks.SCENE_TASKS, never a target task); or a family (play, pretrain_object,
                       # pretrain_spatial, pretrain_goal, pretrain_long) or a list of task names
  episodes_per_task: 30
  explore_episodes: 40 # exploratory random-waypoint episodes
  seed_start: 500000

eval:
  seed_start: 1000000  # held-out initial states; must not overlap any demo or play seed
  n_seeds: 50

annotate:
  annotator: grounded  # grounded (offline, from simulator facts) | openai (any OpenAI-compatible VLM server)
  openai:
    base_url: ""       # e.g. http://localhost:8000/v1 (vLLM, SGLang, Ollama) or a hosted API
    model: ""
    api_key_env: OPENAI_API_KEY   # name of the environment variable holding the key (never the key itself)
    frames: 8          # frames sampled across the episode, per camera
    timeout_s: 60.0
    max_retries: 3
    backoff_s: 1.0
    concurrency: 4
  # edited or new instructions for `synthesize`: the source task's real first frames, another instruction
  prompt_variations:
    - {source: object_red_plate, instruction: put the green cube on the plate}
    - {source: object_blue_plate, instruction: put the red cube on the plate}
    - {source: goal_red_basket, instruction: put the blue cube in the basket}
    - {source: spatial_left_basket, instruction: put the yellow cube on the right in the basket}
    - {source: goal_stack_red_blue, instruction: stack the blue cube on the red cube}

vision:                # the frozen encoder V (+ decoder), trained on play frames by `pretrain`
  channels: 32         # patch feature dim C (grid 8x8 at 64x64)
  width: 32
  steps: 6000
  batch: 32
  lr: 0.002

worldmodel:            # the video model, in V's latent space
  keyframes: 8         # K keyframes predicted per chunk
  stride: 2            # dataset frames between keyframes (synthetic videos run at 10 / stride fps)
  hidden: 128
  blocks: 4
  attention_heads: null # heads of a self-attention layer over both views' cells in every block (null: none)
  batch: 32
  pretrain_steps: 6000
  pretrain_lr: 0.001
  precision: null      # bf16: pretrain_video and finetune_video train under bfloat16 autocast (the weights, gradients
                       # and optimiser state stay float32; sampling runs in float32); null: float32 throughout
  variant: full        # fine-tuning: full | lora
  lora_rank: 8
  grounding: true      # fine-tuning adds instruction grounding maps (the named objects' boxes in the first frame)
  base_grounding: null # true: the base video model already learns from grounding maps, those of each play
                       # episode's declared sub-goals (needs grounding: true); null: fine-tuning adds them
  track: null          # true: fine-tuning adds a gripper-track regressor, and the video model draws the agentview
                       # gripper where its track puts it (worldmodel/track.py); null: the model places it itself
  track_hand: null     # true (with track): the track also carries the hand's position and finger gap per keyframe
                       # (observation.state); the regressor predicts them and both views read them, so the wrist
                       # view, which moves with the hand, is told its height; null: the agentview centroids alone
  track_hand_delta: null # true (with track_hand): the video model reads the hand's states as changes from where
                       # each chunk starts, and that start (the wrist view moves by how far the hand moves); null:
                       # the K future states as they are
  track_wrist_prior: null # true (with track_hand_delta): the wrist view also reads the chunk's start frame reprojected
                       # to each keyframe's hand position (worldmodel/reprojection.py: where the table is seen from
                       # there); null: the hand's states alone
  track_motion: null   # true (with track): the track regressor also reads the motion the episode's description states
                       # (peak speed, travelling height, the first gripper event's time, the duration;
                       # annotate/motion.py), the expert's style that no first frame shows; null: the prompt's words
  track_motion_dropout: null # (with track_motion) probability that a training sample's described task timing (first
                       # gripper event, duration) is unknown, so the regressor can be told the style alone: a prompt
                       # variation's rollout and the swap test's other instruction keep the source demo's speed and
                       # height, not its task's timing; null: every motion whole
  track_play: null     # true: the track regressor also learns from the base's play episodes in the regime's scenes
                       # (as many per minibatch as demos; the video model still learns from the demos alone)
  finetune_steps: 3000
  finetune_lr: 0.0005
  motion_weight: null  # fine-tuning's extra loss weight on the latent cells that move (null: none; see motion_weights)
  base_motion_weight: null # the same weight in the base video model's pretraining (null: none)
  finetune_play_share: null # share of every fine-tuning minibatch drawn from the base's play episodes in the
                       # regime's scenes (their grounded prompts and maps), so the few demos specialise the base
                       # without replacing what the play data taught it (null: the demos only)
  sample_steps: 8      # Euler steps per chunk
  sample_noise: null   # eta in [0, 1]: each step draws this share of fresh noise (VideoModel.sample); null: Euler
  guidance: 8.0        # classifier-free guidance weight (1 = off); chosen by the critic's kept count on the quick
                       # regime-10 synthesize plan (README, world model section)
  track_guidance: null # with track: the same guidance on the gripper track, against a branch without it (one more
                       # model call per Euler step); null: the track is an ordinary input (as 1)
  composite: null      # a change threshold: generated frames keep the real first frame's pixels where the decoded
                       # video has not changed (worldmodel/decoding.py); null: V's decoder alone
  heldout_per_task: 3  # fresh expert episodes per task for video metrics
  heldout_seed_start: 2000000
  eval_keyframes: 16   # horizon of the held-out metrics, in keyframes

synthesize:
  source: worldmodel       # worldmodel (the fine-tuned video model) | oracle (the simulator replays each plan entry:
                           # the source demo's initial state, the scripted expert, a fresh style; a perfect world model)

synth:
  rollouts_per_episode: 4  # N samples per (source episode, prompt)
  use_variations: true     # also roll out annotate.prompt_variations on their source tasks' first frames
  novel_tasks: null        # null (none) | all | a family (novel_goal, ...) | names from sim.tasks.NOVEL_TASKS:
                           # instructions demonstrated nowhere, rolled out on the first frames of every regime
                           # demo in their scene; `ablate` then also evaluates every cell on them
  extra_starts: null       # per task, this many demos from outside the regime lend the plan their first frame, its
                           # setting and initial state only (never their actions or later frames: a scene seen, not
                           # demonstrated), each rolled out like a regime demo with that regime demo's described
                           # motion and length; null: the regime's own first frames only
  variation_guidance: null # the video model's guidance weight for the variation rollouts (another instruction than
                           # the first frame's demo followed, so the text has more to override); null: as the others
  max_keyframes: 32        # cap on a rollout's length, in keyframes
  batch: 32                # rollouts generated together (speed only)
  previews: 8              # mp4 previews and contact-sheet rows

critic:
  threshold: 0.5           # keep a rollout when instruction x consistency >= threshold

policy:                # the VLA every policy stage trains (same optimiser, steps and seeding for every method)
  hidden: 128
  heads: 4
  layers: 3            # transformer F over [text, image, r_exp, r_imp]
  expert_layers: 2     # flow-matching action expert (cross-attends to every F output)
  chunk: 8             # actions predicted per call
  execute: 4           # receding horizon: actions executed before re-planning
  flow_steps: 10       # Euler steps at inference
  batch: 64
  lr: 0.001            # adaptation (every method alike)
  pretrain_lr: 0.002   # pretrain_policy
  steps: 3000          # adaptation steps on the target demos (baseline, foca, phase2, igm)
  pretrain_steps: 6000 # pretrain_policy on play
  init: pretrained     # pretrained (from pretrain_policy) | scratch
  checkpoint_every: 500

foca:
  losses: fm+exp+imp   # stage foca: '+'-joined terms of fm, exp, imp
  n_exp: 2             # explicit tokens in total, n_exp / 2 per view. The paper's 4 per view sit next to ~256
                       # image tokens per view in pi0 (1.6 %); here a view has 17 image tokens, so 1 per view keeps
                       # a similar share and FOCA's step cost near the baseline's (bench/train_speed.py measures it)
  exp_width: 32        # P_exp's width (its 2 blocks decode N_p box queries from the view's r_exp outputs)
  exp_init: adaptive   # adaptive (from V's pooled features) | random
  exp_weight: 0.1
  imp_weight: 0.1
  temperature: 0.1
  gamma: 0.9           # future offset k ~ truncated Geometric(1 - gamma) on 1..k_max
  k_max: 20
  future_frames: 1     # 1: single future frame; 3: t+k, t+2k, t+3k (multi-frame variant)
  roi_grid: 2          # N_p = roi_grid^2 future patch features per view: 4, the paper's decoder "query length 4
                       # for each observation" (its implementation details); P_exp decodes them from PE(box) queries

phase1:                # FOCA pre-training on synthetic videos only (no actions, no L_fm)
  losses: imp          # implicit-only (DESIGN: "implicit-only pretrained FOCA policy"); imp+exp adds explicit
  steps: 2000
  anchor: null         # from the base VLA: after every update each base parameter moves lr_t x anchor of the way
                       # back to its base value (decoupled L2-SP), so phase 1 drifts about 1 / anchor at most;
                       # FOCA's new tokens and heads are free. null: no pull (needs policy.init=pretrained)
  replay_filter: null  # true: phase 1 trains only on the kept videos whose IDM pseudo-actions (igm.labels), replayed
                       # open loop in the simulator from the source demo's initial state, achieve their instruction
                       # (the replay-consistency test as a filter, as igm.replay_filter); null: on every kept video

phase2:                # from phase1, train on the regime's real demos
  losses: fm+imp
  synthetic_fraction: 0.0  # share of each minibatch from the synthetic videos (FOCA terms only, no action loss);
                           # 0 is the paper's phase 2 (FOCA(D.G.)), > 0 co-trains (ablate's foca_cotrain methods)

evaluate:
  policy: baseline     # which policy stage to evaluate
  suite: target        # target: the 10 target tasks | play: held-out play skills (pretrain_policy's zero-shot check)
  horizon_factor: 2.0  # step limit per task = factor x the longest expert demo of that task
  videos: 4            # rollout mp4s written
  envs: 50             # simulators stepped in lockstep (one batched policy call for all)

idm:                   # DreamGen's inverse dynamics model (stage idm), trained on play + the regime's demos
  horizon: 8           # H: frame pair (t, t+H) -> a_t..a_{t+H-1}; a multiple of worldmodel.stride
  objective: regression  # regression | flow
  steps: 3000
  batch: 64
  lr: 0.0005
  blur: null           # max Gaussian blur (px) of a blurred copy of the training frames that half of each
                       # minibatch's pairs read, so the IDM reads a smeared generated gripper where it is
                       # (frames.blurred); null: sharp frames only
  heldout_per_task: 2

igm:
  synthetic_fraction: 0.5  # share of each IGM minibatch drawn from the pseudo-labelled synthetic data
  pseudo_source: synthetic # synthetic (the synthesize stage's videos) | real (the IDM's labels of the regime's own
                           # demo videos, at the same keyframe stride: labelling and mixing without new content)
  replay_filter: null      # true: train only on the videos whose pseudo-actions, replayed open loop in the simulator
                           # from the video's initial state, achieve its instruction; null: on every labelled video
  labels: state            # a video's hand actions: state (the IDM's read hand path, keyframe to keyframe) | chunk
                           # (DreamGen's: the mean of the sliding windows' action chunks); the gripper is chunk's |
                           # grasp (state, the first close moved to the read path's lowest point within idm.horizon) |
                           # plan (the hand path the video was made from: a hand track's plan, the oracle expert's or
                           # with pseudo_source=real the demo's recorded path; the gripper state's)

seeds: 1               # ablate: training seeds seed, seed+1, ... per cell
ablate:
  methods: [baseline, igm, foca_imp, foca_dg, foca_full]
  regimes: []          # empty: just `regime`
  executor: local      # runtime: local (cells in turn, in this process) | ray (shared stages here, then every cell
                       # as a Ray task; pip install -e ".[ray]")
  cpus_per_cell: 1     # runtime, ray: CPUs a cell's task reserves, and its torch threads
  gpus_per_cell: 0     # runtime, ray: GPUs a cell's task reserves (fractions share one)

ray:
  address: ""          # runtime: empty = a Ray started for this run on this machine; HOST:PORT joins a running cluster
                       # whose workers see the same outputs directory

peer:                  # stage peer: LeRobot's ACT trained by lerobot-train on the regime's demos (offline, CPU)
  policy: act          # the LeRobot policy type (act)
  steps: 0             # 0: matched budget, steps x batch = policy.steps x policy.batch (training samples seen)
  batch: 0             # 0: policy.batch
  lr: 1.0e-4           # transformer and backbone alike: the backbone starts random (no ImageNet weights offline)
  chunk_size: 20       # actions per prediction (2 s at 10 Hz, ACT's chunk length in seconds)
  n_action_steps: 10   # actions executed before re-planning
  dim_model: 512       # ACT's default sizes from here on
  n_heads: 8
  dim_feedforward: 3200
  n_encoder_layers: 4
  n_vae_encoder_layers: 4
  extra_args: []       # more lerobot-train flags, e.g. ["--policy.kl_weight=20"]
  num_workers: 1       # dataloader workers (runtime: speed only)
  device: cpu          # lerobot-train's --policy.device, e.g. cuda (runtime); evaluation runs on the CPU

device: auto           # where our trainers (V, video model, IDM, policies), encoders and evaluation compute: auto
                       # (CUDA when torch sees a GPU, else the CPU) | cpu | cuda | cuda:N. Runtime, never hashed: a
                       # GPU changes results only in the last bits, like a thread count. Data and saved weights
                       # stay on the CPU. (peer.device is lerobot-train's own.)

tracking:              # experiment logger for every training stage: runtime keys of the runner, never hashed (logging
                       # cannot change a result); logs go to <outputs>/tracking/<stage>/<hash>/
  backend: none        # none | tensorboard | wandb (the peer's lerobot-train gets --wandb.* for wandb)
  project: dreamfoca   # wandb project
  wandb_mode: offline  # offline (no network; `wandb sync DIR` uploads later) | online
