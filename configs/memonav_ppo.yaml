# The direction recipe (configs/memonav_direction.yaml, the paper-sized MemoNav) sized for about
# 20 minutes of one H100 and ending in a PPO stage that takes over: the forward-tolerant expert
# (it walks on while the move ahead lands at most 0.1 m further from the goal than the best
# heading's), shorter pretraining and imitation stages, then 40 PPO updates at lr 1e-4 with the
# expert's cross-entropy fading over 20 updates and PPO's STOP term (`ppo.stop_coef`), which keeps
# STOP's level where the expert puts it.  bf16 compute.
# At paper scale (docs/RESULTS.md, one H100, with run.time_limit_s=1100): val 1-goal hard SR 6.4 %
# without ppo.stop_coef; with configs/memonav_goal_match.yaml (this file + agent.goal_match) 37.7 %.
base: memonav_direction.yaml
agent: {compute_dtype: bfloat16}
env: {expert_forward_slack: 0.1}
pretrain: {steps: 300}
vis_pretrain: {steps: 600}
bc: {updates: 220}
dagger: {updates: 30, beta_updates: 12, value_coef: 0.0}
ppo: {updates: 40, lr: 1.0e-4, expert_decay_updates: 20, stop_coef: 1.0}
eval: {every: 0}
run: {checkpoint_every: 50, keep_checkpoints: 10}
