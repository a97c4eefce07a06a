# configs/memonav_ppo.yaml with `agent.goal_match` (beyond the paper): the policy also reads the
# F_loc similarity of the current view and of each memory node to the goal.
# At paper scale (docs/RESULTS.md, one H200, 1,101 s of training): val 1-goal hard SR 47.0 %,
# test 1-goal SR 45.8 %, 2-/3-/4-goal PR 30.3 / 20.7 / 16.5 %.
base: memonav_ppo.yaml
agent: {goal_match: true}
