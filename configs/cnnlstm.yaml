# CNN-LSTM baseline (the paper's reproduction): no map; goal and observation embeddings
# concatenated and projected, four consecutive frames condensed, then the LSTM policy.
base: memonav.yaml
agent: {variant: cnnlstm, ltm: none, forgetting: false}
run: {stages: [bc, ppo]}
