# CNN-LSTM baseline (the paper's reproduction): the cnnlstm preset (no map; goal and observation
# embeddings concatenated and projected, four consecutive frames condensed, then the LSTM policy).
# No map means no F_loc, so no pretraining stage.
base: memonav.yaml
agent: {variant: cnnlstm}
run: {stages: [bc, ppo]}
