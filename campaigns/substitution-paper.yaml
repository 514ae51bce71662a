# The paper's backbone substitution (its Table 3) at the paper's sizes, for a machine with a GPU
# and time (docs/substitution.md): the paper campaign's 50,000-attempt collection and audit gate,
# then BC with each backbone on that one dataset under the identical schedule (50 epochs, Adam
# 3e-4, batch 256) and seed, then each backbone's Stage-0 (100 open + 100 single gated).
#
#   parallelcbf run substitution --campaign campaigns/substitution-paper.yaml
#
# The paper: GRU hidden 128 (~65 k parameters; ours 66,308) plateaus at BC loss 0.0595; the
# causal Transformer d_model 256, 4 layers, 8 heads, context 64 (~3.17 M; ours 3,173,124)
# reaches 0.00603. Device: auto, so every stage (collection, each BC, each Stage-0) runs on CUDA
# where torch.cuda.is_available(), else on the CPU; the ledger records which with each artifact
# (metadata.device), and GPU and CPU runs give different shards and checkpoints. Not yet run:
# it waits for the faster Transformer (branch tf) and the ssm backbone.
name: substitution-paper
seed: 42
description: The paper's Layer-3 substitution (Table 3) on the paper campaign's dataset.
environment:
  name: toy2d
device: auto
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
  # every backbone's network: this section, its backbone set, substitution.policies applied
  backbone: gru
  hidden_sizes: [256, 256]  # the MLP
  hidden_size: 128          # the paper's GRU: hidden 128, one layer
  d_model: 256
  num_heads: 8
  num_layers: 1
  context: 64               # the GRU's BPTT window and the Transformer's context K = 64
  init_log_std: -1.0
substitution:
  # the paper's two, the state-space backbone its roadmap names next, then the MLP baseline
  backbones: [gru, transformer, ssm, mlp]
  policies:
    transformer: {num_layers: 4}   # d_model 256, 8 heads, context 64 from policy
    ssm: {d_model: 128, num_layers: 4, d_state: 16}   # Mamba-style, about the Transformer's depth
stages:
  # bc and stage0 run in the substitution; critic and ppo are required by the spec model
  bc: {epochs: 50, batch_size: 256, learning_rate: 0.0003, val_fraction: 0.1}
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
  # the paper campaign's BC gate (the GRU's 0.0595 fails max_val_loss, as V24 did), but with
  # an overfit ratio the paper's own Transformer run satisfies (0.00604 / 0.00150 = 4.0 at epoch
  # 50): the monitors run during training, and 1.3 would stop it long before Table 3's epoch 50
  bc: {max_val_loss: 0.05, plateau_window: 10, plateau_min_delta: 0.0001, max_train_val_ratio: 5.0}
  critic: {min_explained_variance: 0.6}
  ppo: {max_approx_kl: 0.03, max_clip_fraction: 0.3, max_collisions: 0, min_success_rate: 0.85}
  stage0: {min_success_rate: 0.85, max_collisions: 0, max_out_of_arena: 0}
