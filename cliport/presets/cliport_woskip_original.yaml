# The original code's "w/o skips" agent: Transporter ResNet43 plus the plain CLIP decoder,
# without language and without laterals (kept to reproduce the original's numbers).
extends: cliport
goal: none
streams:
  spatial: {type: resnet43_8s}
  semantic:
    type: unet_woskip
    vision: {type: clip_rn50, weights: openai}
  laterals: false
