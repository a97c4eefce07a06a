# MemoNav, paper-sized: 64×252 RGB-D panoramas, 100-slot memory, GATv2 + LTM (embedding) +
# forgetting (p = 0.2, at evaluation), F_vis GN-ResNet-18 base 32, 2-layer LSTM 512.
# `agent.variant` applies its preset (memonav: gatv2, ltm embedding, forgetting on); keys given
# next to it override the preset.
env:
  panorama: {height: 64, width: 252}
  max_steps: 500
scenes: {source: procedural, train_count: 200, val_count: 20, num_boxes: 64}
pool: {kind: 1goal_hard, size: 2048, refresh_every: 50}
agent: {variant: memonav, forget_fraction: 0.2}
pretrain: {steps: 2000, batch: 128}
bc: {updates: 2000, num_envs: 256, clip_len: 100, lr: 1.0e-4}
ppo: {updates: 1000, num_envs: 1024, rollout_len: 64, epochs: 2, minibatches: 8, lr: 2.5e-5}
eval: {every: 100, episodes: 256, kind: 1goal_hard}
run: {seed: 0, stages: [pretrain, bc, ppo], log_every: 10, checkpoint_every: 100}
