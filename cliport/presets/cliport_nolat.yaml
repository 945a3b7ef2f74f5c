# Two-stream CLIP LingUNet without lateral connections (an extra variant of the original code).
extends: cliport
streams:
  spatial: {type: resnet43_8s}
  laterals: false
