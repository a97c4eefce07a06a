# configs/memonav_ppo.yaml with `agent.goal_match` (beyond the paper): the policy also reads the
# F_loc similarity of the current view and of each memory node to the goal.
# At paper scale (docs/RESULTS.md, one H100, with run.time_limit_s=1100, which stopped PPO after
# update 23): val 1-goal hard SR 37.7 %, test 1-goal SR 34.2 %, 2-/3-/4-goal PR 19.3 / 13.9 / 8.7 %.
base: memonav_ppo.yaml
agent: {goal_match: true}
