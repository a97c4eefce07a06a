# MemoNav, paper-sized: 64×252 RGB-D panoramas, 100-slot memory, GATv2 + LTM (embedding) +
# forgetting (p = 0.2, at evaluation), F_vis GN-ResNet-18 base 32, 2-layer LSTM 512.
# `agent.variant` applies its preset (memonav: gatv2, ltm embedding, forgetting on); keys given
# next to it override the preset.
env:
  panorama: {height: 64, width: 252}
  max_steps: 500
scenes: {source: procedural, train_count: 200, val_count: 20, num_boxes: 64}
# Imitation pools mix 1-goal 1.5–10 m and 2–4-goal episodes; 4096 episodes renewed every 20 updates
# keep BC from memorising them (bc/ce_fresh_pool against bc/ce_train_pool).
pool: {kind: 1goal_hard, imitation_kind: imitation, size: 4096, refresh_every: 20}
agent: {variant: memonav, forget_fraction: 0.2}
pretrain: {steps: 2000, batch: 128}
# The recipe, sized for about 20 minutes of one H100: BC on random-phase clips with STOP up-weighted
# and the goal panoramas at random yaw; DAgger with actuation noise, β 0.5 → 0, the critic fitted to
# its returns; PPO with noise, a short value-only warm-up and a decaying expert cross-entropy term.
bc: {updates: 600, num_envs: 256, clip_len: 100, lr: 1.0e-4, stop_weight: 5.0}
dagger: {updates: 200, num_envs: 256, rollout_len: 64, lr: 5.0e-5, stop_weight: 5.0, beta_start: 0.5,
         beta_end: 0.0, beta_updates: 100, wrong_stop: expert, noise: true}
ppo: {updates: 40, num_envs: 1024, rollout_len: 64, epochs: 2, minibatches: 8, lr: 2.5e-5, noise: true,
      value_warmup_updates: 4, value_clip: 1.0, expert_coef: 0.5, expert_decay_updates: 40}
eval: {every: 100, episodes: 256, kind: 1goal_hard}
run: {seed: 0, stages: [pretrain, bc, dagger, ppo], log_every: 10, checkpoint_every: 100}
