# The backbone substitution at smoke size (the paper's Table 3 experiment, docs/substitution.md):
# one collection of 2,000 attempts and its audit gate, then behaviour cloning with every backbone
# of `substitution.backbones` on that one dataset under the identical `stages.bc` settings and
# seed, then each backbone's Stage-0. Sized for 2 cores: the smoke sizes of each backbone
# (the Transformer d_model 64, 2 layers, 4 heads, context 16; the SSM d_model 64, 2 layers).
#
#   parallelcbf run substitution --campaign campaigns/substitution.yaml
#
# The spec is the run's only configuration; `substitution` is part of it, so the prereg hash
# covers the backbone list and each backbone's sizes.
name: substitution
seed: 20261214
description: >
  Smoke-size backbone substitution: one dataset, one BC schedule, each backbone's Stage-0.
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
  # every backbone's network is this section with its backbone set and the overrides of
  # substitution.policies.<backbone> applied (the one definition: NetworkSettings)
  backbone: mlp             # what the pipeline flows would train; the substitution sets its own
  hidden_sizes: [128, 128]  # the MLP
  hidden_size: 64           # the GRU
  d_model: 64
  num_heads: 4
  num_layers: 1
  context: 16               # the GRU's BPTT window, the Transformer's attention window
  init_log_std: -1.0
substitution:
  # the backbones trained, in order: each one of parallelcbf_core.algorithms.policies.BACKBONES
  backbones: [mlp, gru, transformer, ssm]
  policies:
    transformer: {d_model: 64, num_layers: 2, num_heads: 4, context: 16}
    ssm: {d_model: 64, num_layers: 2, d_state: 16}
stages:
  # bc and stage0 run here; critic and ppo are required by the spec model (the pipeline
  # flows could run this spec too) and unused by the substitution flow
  # each section is the settings model the stage's class takes: BCConfig, DAggerConfig,
  # CriticConfig, PPOConfig (parallelcbf_core.algorithms) and Stage0Config (evaluation)
  bc:
    epochs: 10
    batch_size: 256
    learning_rate: 1.0e-3
    weight_decay: 1.0e-4
    val_fraction: 0.1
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
  critic: {min_explained_variance: 0.5}
  ppo: {max_approx_kl: 0.05, max_clip_fraction: 0.5, max_collisions: 0, min_success_rate: 0.80}
  stage0: {min_success_rate: 0.85, max_collisions: 0, max_out_of_arena: 0}
