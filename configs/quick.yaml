# CPU-sized run (a few minutes on a laptop): one walled room, 16×63 panoramas, tiny networks.
base: memonav.yaml
env:
  panorama: {height: 16, width: 63}
  max_steps: 100
scenes: {source: room, room_size: 4.0, num_boxes: 8}
pool: {kind: 1goal_easy, imitation_kind: imitation, size: 64, refresh_every: 25}
agent: {embed_dim: 32, hidden: 64, capacity: 16, vis_base_width: 8, loc_base_width: 8, ffn: 64,
        heads: 2, action_embed: 8, max_degree: 4, vis_blocks: [1, 1, 1, 1]}
pretrain: {steps: 60, batch: 32, eval_every: 30, eval_queries: 32}
bc: {updates: 60, num_envs: 16, clip_len: 40, lr: 1.0e-3}
dagger: {updates: 20, num_envs: 16, rollout_len: 32, lr: 3.0e-4, beta_updates: 10}
ppo: {updates: 20, num_envs: 16, rollout_len: 32, minibatches: 2, lr: 1.0e-4, remat: false, value_warmup_updates: 2,
      expert_coef: 0.5, expert_decay_updates: 20}
eval: {every: 20, episodes: 32, kind: 1goal_easy}
run: {log_every: 5, checkpoint_every: 20}
