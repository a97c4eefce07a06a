# configs/memonav_ppo.yaml with a second target in F_vis's pretraining (beyond the paper's recipe;
# the model is the paper's): half of each batch's poses are drawn within the success radius and the
# pretraining head also says whether the goal is there, so F_vis learns the goal's nearness from
# the current and the goal panorama.  The head is dropped afterwards; the policy reads F_vis only.
# At paper scale with agent.variant=vgm (docs/RESULTS.md, one H200): test 1-goal hard SR 23.4 %,
# against 10.0 % for VGM by configs/memonav_ppo.yaml.
base: memonav_ppo.yaml
vis_pretrain: {near_coef: 1.0, near_share: 0.5}
