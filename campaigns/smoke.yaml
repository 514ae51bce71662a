# The demo campaign: small enough for `make demo` on 2 cores in minutes, and it must pass
# every one of its own pre-registered gates. Commit it with `parallelcbf prereg commit`.
#
# The spec is the run's only configuration: every setting a stage uses is here (or takes the
# default of the library's own settings model, which the committed JSON writes out), and every
# threshold a watchdog or gate reads is under `gates`, apart from the settings.
name: smoke
seed: 20261214   # every seed of the run derives from it (parallelcbf_core.seeding)
description: >
  Smoke-size rehearsal of the paper's campaign: same curriculum shape, a few hundred
  attempts, small policies.
environment:
  # the simulator and its settings (parallelcbf_core.envs.settings); the scene geometry is
  # SceneConfig's (parallelcbf_core.envs.scenes): fields left out take its defaults
  name: toy2d
  scene:
    arena_half_width: 3.0     # the arena is [-3, 3]^2 (metres)
    robot_radius: 0.1
    max_obstacles: 6          # obstacle slots (sets the observation size)
    static_radius: [0.2, 0.45]
    moving_radius: [0.15, 0.3]
    moving_speed: [0.2, 0.6]  # m/s of the moving obstacles in `dynamic`
  perception_noise: 0.0       # std (m) of the noise on the observed obstacles
  dt: 0.05                    # fixed by the simulator: written out so the hash commits it
  episode_steps: 200
  accel_limit: 1.0
safety:
  # the filter every stage runs with (collection, DAgger's rollouts and labels, critic warmup,
  # PPO, Stage-0), every setting written out: parallelcbf_core.safety.config defines them
  filter: DualBarrierCBF
  gamma: 0.25               # class-K rate of h(x_{k+1}) >= (1 - gamma) h(x_k)
  backend: torch            # torch (batched) or osqp (per env, the oracle)
  refinements: 2            # re-linearise-and-solve passes after a failed verification
  compile: false            # torch.compile of the full-batch passes
  native: null              # C kernels for CPU float32: null = where available
  horizon: 200              # steps kept safe around moving obstacles (state without one)
  dodge_steps: 20           # longest dodge of the backup library
  backup_slack: 0.001       # metres a new acceptance needs above a committed backup's margin
  moving_obstacles: backup  # backup: the backup gate's guarantee; relative: the old baseline
curriculum:
  total_attempts: 2000
  attempts: {open: 0.18, single: 0.36, multi: 0.26, dynamic: 0.20}
  shard_attempts: 500
predicted_yield:
  # fraction of attempts the scripted teacher completes, per bucket
  per_bucket: {open: 0.995, single: 0.995, multi: 0.95, dynamic: 0.99}
  tolerance_pp: 10.0
policy:
  backbone: mlp
  hidden_sizes: [128, 128]
  # used when the backbone is switched to gru or transformer (a spec change only)
  hidden_size: 64
  d_model: 64
  num_heads: 4
  num_layers: 2             # GRU layers / Transformer layers
  context: 16
  init_log_std: -1.0
stages:
  # each section is the settings model the stage's class takes: BCConfig, DAggerConfig,
  # CriticConfig, PPOConfig (parallelcbf_core.algorithms) and Stage0Config (evaluation)
  bc:
    epochs: 15
    batch_size: 256
    learning_rate: 1.0e-3
    weight_decay: 1.0e-4
    val_fraction: 0.1
  dagger:   # its retraining runs with stages.bc, for epochs_per_round epochs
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
    learning_rate: 1.0e-4
    beta_start: 1.0
    beta_end: 0.1
    scenes: {open: 0.5, single: 0.5}
  stage0:
    episodes: {open: 100, single: 100}           # gated
    report_episodes: {multi: 100, dynamic: 400}  # evaluated and reported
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
  bc: {max_val_loss: 0.10, plateau_window: 5, plateau_min_delta: 1.0e-4, max_train_val_ratio: 2.0}
  dagger: {min_success_rate: 0.70, max_train_val_ratio: 3.0}
  critic: {min_explained_variance: 0.5}
  ppo: {max_approx_kl: 0.05, max_clip_fraction: 0.5, max_collisions: 0, min_success_rate: 0.80}
  stage0: {min_success_rate: 0.85, max_collisions: 0, max_out_of_arena: 0}
