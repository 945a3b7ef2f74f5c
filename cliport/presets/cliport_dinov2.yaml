# Example: CLIPort with DINOv2 ViT-B/14 vision (timm, LVD-142M) and the paper's CLIP text encoder.
extends: cliport
streams:
  semantic:
    vision: {type: timm, model: vit_base_patch14_dinov2.lvd142m, weights: pretrained}
