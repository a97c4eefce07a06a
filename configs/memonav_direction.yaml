# The paper-sized MemoNav (configs/memonav.yaml) with the direction recipe (beyond the paper):
# F_vis pretrained on the goal's direction before BC (1000 steps of 256 random reachable poses,
# its scores on the val houses logged with BC's first record as vis_pretrain/val_*), then trained
# by BC at a fifth of BC's rate (1e-4, the rate of the plain BC run), frozen in DAgger and PPO,
# and the bearing head as BC's auxiliary loss.  BC runs at lr 5e-4: the reference's 1e-4 was set
# for 16 clips per batch (this batch has 256), and at quick sizes in houses a 3x rate is what makes
# STOP depend on the distance to the goal.  STOP's weight is calibrated (logits + log(stop_weight)
# inside the weighted CE), so the policy's own P(STOP) is not inflated 5x.  DAgger replays 64
# expert streams beside its learner envs and adds BC's loss on their clips (rehearsal), so its
# on-policy updates do not undo what BC learnt.
# At paper scale (docs/RESULTS.md): val 1-goal hard SR 6.8 % with this config and
# dagger.updates=80 (one H200, 9.71 M env-steps); 2.4 % without rehearsal and 40 DAgger updates,
# 1.5 % with F_vis frozen in BC (bc.vis_lr_scale=0) and STOP uncalibrated (one H100).
base: memonav.yaml
vis_pretrain: {steps: 1000, batch: 256}
agent: {bearing_head: true}
bc: {bearing_coef: 3.0, vis_lr_scale: 0.2, lr: 5.0e-4, stop_calibrated: true}
dagger: {vis_lr_scale: 0.0, stop_calibrated: true, rehearsal_envs: 64}
ppo: {vis_lr_scale: 0.0}
