# VGM (ICCV 2021): GCN graph memory, no LTM, no forgetting; otherwise as memonav.yaml.
base: memonav.yaml
agent: {variant: vgm, graph: gcn, ltm: none, forgetting: false}
