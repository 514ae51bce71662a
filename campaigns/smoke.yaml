# The demo campaign: small enough for `make demo` on 2 cores in minutes, and it must pass
# every one of its own pre-registered gates. Commit it with `parallelcbf prereg commit`.
name: smoke
seed: 20261214
environment: toy2d
description: >
  Smoke-size rehearsal of the paper's campaign: same curriculum shape, a few hundred
  attempts, small policies.
curriculum:
  total_attempts: 800
  attempts: {open: 0.18, single: 0.36, multi: 0.26, dynamic: 0.20}
  shard_attempts: 200
predicted_yield:
  # fraction of attempts the scripted teacher completes, per bucket
  per_bucket: {open: 0.995, single: 0.995, multi: 0.95, dynamic: 0.99}
  tolerance_pp: 10.0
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
bc:
  max_val_loss: 0.10
  plateau_window: 5
  plateau_min_delta: 1.0e-4
  max_train_val_ratio: 1.5
dagger:
  min_success_rate: 0.70
critic:
  min_explained_variance: 0.5
ppo:
  max_approx_kl: 0.05
  max_clip_fraction: 0.5
  max_collisions: 0
  min_success_rate: 0.80
stage0:
  episodes: {open: 100, single: 100}
  min_success_rate: 0.85
  max_collisions: 0
