env:
  panorama:
    height: 64
    width: 252
    vfov_deg: 78.5
    camera_height: 0.88
    max_depth: 10.0
    backend: fast
    fast_variant: auto
  motion:
    forward_m: 0.25
    turn_deg: 10.0
    substeps: 3
    contact_impedance: 0.999
    contact_restoring: 0.05
    contact_leak: 0.01
    nearest_boxes: 8
    noise: false
    noise_forward_mean_m: 0.245
    noise_forward_std_m: 0.004
    noise_lateral_mean_m: 0.002
    noise_lateral_std_m: 0.002
    noise_left_mean_deg: 11.3
    noise_left_std_deg: 0.3
    noise_right_mean_deg: 11.1
    noise_right_std_deg: 0.5
  max_steps: 500
  success_distance: 1.0
  stuck_steps: 100
  stuck_tolerance: 0.01
  slack_reward: -0.001
  progress_reward: 0.2
  success_reward: 10.0
  have_been_radius: 1.0
  have_been_recent: 10
scenes:
  source: procedural
  train_count: 200
  val_count: 20
  num_boxes: 64
  room_size: 4.0
pool:
  kind: 1goal_hard
  size: 2048
  refresh_every: 50
agent:
  variant: memonav
  graph: gatv2
  ltm: embedding
  ltm_in_wm: true
  forgetting: true
  forget_fraction: 0.2
  train_forgetting: false
  capacity: 100
  similarity_threshold: 0.75
  embed_dim: 512
  hidden: 512
  lstm_layers: 2
  action_embed: 32
  num_actions: 4
  vis_base_width: 32
  loc_base_width: 64
  heads: 4
  ffn: 1024
  dropout: 0.1
  vis_blocks:
  - 2
  - 2
  - 2
  - 2
  graph_layers: 3
  max_degree: 8
  graph_impl: neighbours
  graph_gather: onehot
  time_table: 510
  frames: 4
  compute_dtype: bfloat16
pretrain:
  steps: 250
  batch: 128
  lr: 0.0003
  temperature: 0.1
  max_offset: 0.3
  eval_every: 500
  eval_queries: 256
bc:
  updates: 300
  num_envs: 256
  clip_len: 100
  lr: 0.0001
  max_grad_norm: 1.0
  aux_coef: 1.0
ppo:
  updates: 40
  num_envs: 1024
  rollout_len: 64
  epochs: 2
  minibatches: 8
  lr: 2.5e-05
  adam_eps: 1.0e-05
  clip: 0.2
  gamma: 0.99
  gae_lambda: 0.95
  value_coef: 0.5
  entropy_coef: 0.01
  aux_coef: 1.0
  max_grad_norm: 0.2
  remat: true
eval:
  every: 100000
  episodes: 256
  kind: 1goal_hard
  greedy: false
run:
  seed: 0
  stages:
  - pretrain
  - bc
  - ppo
  log_every: 5
  checkpoint_every: 15
  keep_checkpoints: 3
  devices: 0
