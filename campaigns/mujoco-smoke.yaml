# The smoke campaign on the 3-D MuJoCo quadrotor: the same pipeline, gates and filter as
# campaigns/smoke.yaml, on the other simulator. Smaller: MuJoCo steps cost more than Toy2D's.
name: mujoco-smoke
seed: 20261215
description: 'Smoke-size campaign on the MuJoCo UAV (D = 3): collection, audit, training and Stage-0
  with the unchanged DualBarrierCBF.'
environment:
  name: mujoco_uav
  # the spawn sampler (parallelcbf_core.envs.scenes.SpawnSettings); the arena, the obstacle
  # slots and the drone's radius are the MJCF model's
  scene:
    static_radius: [0.2, 0.45]
    moving_radius: [0.15, 0.3]
    moving_speed: [0.2, 0.6]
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
  total_attempts: 1000
  attempts: {open: 0.18, single: 0.36, multi: 0.26, dynamic: 0.2}
  shard_attempts: 250
predicted_yield:
  per_bucket: {open: 0.995, single: 0.995, multi: 0.92, dynamic: 0.99}
  tolerance_pp: 10.0
policy:
  backbone: mlp
  hidden_sizes: [128, 128]
  hidden_size: 64
  d_model: 64
  num_heads: 4
  num_layers: 2
  context: 16
  init_log_std: -1.0
stages:
  bc: {epochs: 15, batch_size: 256, learning_rate: 0.001, weight_decay: 0.0001, val_fraction: 0.1}
  dagger:
    rounds: 2
    num_envs: 256
    scenes: {open: 0.3, single: 0.4, multi: 0.3}
    epochs_per_round: 5
  critic:
    num_envs: 256
    rollout_steps: 200
    iterations: 3
    epochs: 15
    scenes: {open: 0.5, single: 0.5}
  ppo:
    iterations: 8
    num_envs: 256
    rollout_steps: 64
    update_epochs: 4
    num_minibatches: 4
    learning_rate: 0.0001
    beta_start: 1.0
    beta_end: 0.1
    scenes: {open: 0.5, single: 0.5}
  stage0:
    episodes: {open: 100, single: 100}
    report_episodes: {multi: 100, dynamic: 400}
gates:
  audit:
    max_nonfinite: 0
    action_limit: 1.0
    scene_tolerance: 0.02
    min_action_std: 0.05
    max_abs_action_mean: 0.5
    min_episode_length: 2
    max_episode_length: 200
    length_outlier_z: 6.0
    max_length_outlier_fraction: 0.01
  bc: {max_val_loss: 0.1, plateau_window: 5, plateau_min_delta: 0.0001, max_train_val_ratio: 2.0}
  dagger: {min_success_rate: 0.7, max_train_val_ratio: 3.0}
  critic: {min_explained_variance: 0.5}
  ppo: {max_approx_kl: 0.05, max_clip_fraction: 0.5, max_collisions: 0, min_success_rate: 0.8}
  stage0: {min_success_rate: 0.85, max_collisions: 0, max_out_of_arena: 0}
