# The direction recipe (configs/memonav_direction.yaml, the paper-sized MemoNav) sized for about
# 20 minutes of one H100 and ending in a PPO stage that takes over: the forward-tolerant expert
# (it walks on while the move ahead lands at most 0.1 m further from the goal than the best
# heading's), shorter pretraining and imitation stages (BC 160 updates), then 50 PPO updates at
# lr 1e-4 with the expert's cross-entropy fading over 20 updates and PPO's STOP term
# (`ppo.stop_coef`), which keeps STOP's level where the expert puts it.  bf16 compute.
# The whole run takes about 1,100 s on one H200 (docs/RESULTS.md, "goal_match with 50 PPO updates").
# With configs/memonav_goal_match.yaml (this file + agent.goal_match): val 1-goal hard SR 47.0 %.
base: memonav_direction.yaml
agent: {compute_dtype: bfloat16}
env: {expert_forward_slack: 0.1}
pretrain: {steps: 300}
vis_pretrain: {steps: 600}
bc: {updates: 160}
dagger: {updates: 30, beta_updates: 12, value_coef: 0.0}
ppo: {updates: 50, lr: 1.0e-4, expert_decay_updates: 20, stop_coef: 1.0}
eval: {every: 0}
run: {checkpoint_every: 50, keep_checkpoints: 10}
