# VGM (ICCV 2021): the vgm preset (GCN graph memory, no LTM, no forgetting); otherwise as memonav.yaml.
base: memonav.yaml
agent: {variant: vgm}
