# The paper-sized MemoNav (configs/memonav.yaml) with the direction recipe (beyond the paper):
# F_vis pretrained on the goal's direction before BC (1000 steps of 256 random reachable poses,
# its scores on the val houses logged with BC's first record as vis_pretrain/val_*), then frozen in
# BC, DAgger and PPO (vis_lr_scale 0: trained at BC's rate the pretraining is erased), and the
# bearing head as BC's auxiliary loss.  BC runs at lr 5e-4: the reference's 1e-4 was set for 16
# clips per batch (this batch has 256), and at quick sizes in houses a 3x rate is what makes STOP
# depend on the distance to the goal (docs/RESULTS.md).  On the trivial room this recipe finds the
# goal (greedy SR 0.97 held out); at paper scale it reached 1.5 % SR with lr 1e-4 and with 5e-4 (docs/RESULTS.md).
# STOP's weight is calibrated (logits + log(stop_weight) inside the weighted CE), so the policy's own P(STOP) is
# not inflated 5x: at quick sizes in houses that cut P(STOP) beyond 2 m from 0.053 to 0.012 per step and the
# learner walked 4.2 m instead of 0.9 m (docs/RESULTS.md).
base: memonav.yaml
vis_pretrain: {steps: 1000, batch: 256}
agent: {bearing_head: true}
bc: {bearing_coef: 3.0, vis_lr_scale: 0.0, lr: 5.0e-4, stop_calibrated: true}
dagger: {vis_lr_scale: 0.0, stop_calibrated: true}
ppo: {vis_lr_scale: 0.0}
