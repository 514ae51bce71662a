# The seed paper's campaign: 50,000 attempts over the four-bucket curriculum and the
# Stage-0 gate of >= 85 % success on 200 episodes (100 open + 100 single-static).
name: paper
seed: 42
description: The ParallelCBF paper's pre-registered campaign (Table 2 attempt distribution, Stage-0
  gate).
environment:
  name: toy2d
safety:
  filter: DualBarrierCBF
  gamma: 0.25
  backend: torch
  refinements: 2
  compile: false
  native: null
  horizon: 200
  dodge_steps: 20
  backup_slack: 0.001
  moving_obstacles: backup
curriculum:
  total_attempts: 50000
  attempts: {open: 0.18, single: 0.36, multi: 0.26, dynamic: 0.2}
  shard_attempts: 5000
predicted_yield:
  per_bucket: {open: 0.995, single: 0.995, multi: 0.95, dynamic: 0.99}
  tolerance_pp: 5.0
policy:
  backbone: gru
  hidden_sizes: [256, 256]
  hidden_size: 128
  d_model: 256
  num_heads: 8
  num_layers: 1   # the paper's GRU; its Transformer: backbone transformer, num_layers 4
  context: 64
  init_log_std: -1.0
stages:
  bc: {epochs: 50, batch_size: 256, learning_rate: 0.0003, val_fraction: 0.1}
  dagger:
    rounds: 4
    num_envs: 2048
    scenes: {open: 0.3, single: 0.4, multi: 0.3}
    epochs_per_round: 10
  critic:
    num_envs: 1024
    rollout_steps: 200
    iterations: 4
    epochs: 10
    scenes: {open: 0.5, single: 0.5}
  ppo:
    iterations: 200
    num_envs: 4096
    rollout_steps: 64
    update_epochs: 4
    num_minibatches: 8
    learning_rate: 0.0001
    beta_start: 1.0
    beta_end: 0.05
    scenes: {open: 0.5, single: 0.5}
  stage0:
    episodes: {open: 100, single: 100}
    report_episodes: {multi: 100, dynamic: 400}
gates:
  audit:
    max_nonfinite: 0
    action_limit: 1.0
    scene_tolerance: 0.01
    min_action_std: 0.05
    max_abs_action_mean: 0.5
    min_episode_length: 2
    max_episode_length: 200
    length_outlier_z: 6.0
    max_length_outlier_fraction: 0.01
  bc: {max_val_loss: 0.05, plateau_window: 10, plateau_min_delta: 0.0001, max_train_val_ratio: 1.3}
  dagger: {min_success_rate: 0.8}
  critic: {min_explained_variance: 0.6}
  ppo: {max_approx_kl: 0.03, max_clip_fraction: 0.3, max_collisions: 0, min_success_rate: 0.85}
  stage0: {min_success_rate: 0.85, max_collisions: 0, max_out_of_arena: 0}
